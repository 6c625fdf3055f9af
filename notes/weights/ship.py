"""Ship a run's last.pt as the default weights (fp16, metadata carried over from the shipped file).

    .venv/bin/python notes/weights/ship.py RUN OUT STAGE VERSION "COMMAND" [EVALDIR]

RUN: the run directory (last.pt, config.yaml); OUT: where to write (a candidate first, e.g.
/tmp/cand.pt; mafnet_ros/weights/mafnet.pt once judged better); EVALDIR: judge.sh's folder of
the candidate's `mafnet eval` results, whose summaries become the metadata's metrics.

RUN may instead be a `mafnet average` file (v1.6 on): its ``averaged_from`` training checkpoints
(the ones holding a ``step``) count as stages run one after another from the shipped file (each the
last.pt of a stage that started from the one before), so their steps and wall times are added;
COMMAND is then the `mafnet average` command line and STAGE a label such as "17-18 averaged".
"""
import json, sys, yaml
from pathlib import Path
from mafnet_ros.checkpoint import git_sha, load_checkpoint, read_checkpoint, save_checkpoint

run, out, stage, version, command = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5]
evaldir = Path(sys.argv[6]) if len(sys.argv) > 6 else None
prev = read_checkpoint("mafnet_ros/weights/mafnet.pt")["metadata"]
meta = dict(prev)
if run.is_file():  # a `mafnet average` output
    model, ameta = load_checkpoint(run)
    stages = [read_checkpoint(p) for p in ameta["averaged_from"]]
    stages = [p for p in stages if "step" in p]
    steps = sum(p["step"] for p in stages)
    meta.update(steps=steps, steps_total=prev["steps_total"] + steps,
                wall_time_s=round(prev["wall_time_s"] + sum(p["metadata"]["wall_time_s"] for p in stages), 1),
                seed=[p["train_config"]["seed"] for p in stages],  # the seeds of the stages it adds
                averaged_from=ameta["averaged_from"], batchnorm_statistics=ameta["batchnorm_statistics"],
                command=prev["command"] + f"; {stage}: {command}", version=version, averaged_at_git_sha=git_sha(),
                note="fp16 output of `mafnet average`; loads as float32")
    meta.pop("validation", None)  # the stages' own validations are not this network's
else:
    model, _ = load_checkpoint(run / "last.pt")
    payload = read_checkpoint(run / "last.pt")
    rmeta = payload["metadata"]
    meta.update(steps=payload["step"], steps_total=prev["steps_total"] + payload["step"],
                wall_time_s=round(prev["wall_time_s"] + rmeta["wall_time_s"], 1),
                seed=payload["train_config"]["seed"], train_config=payload["train_config"],
                command=prev["command"] + f"; stage {stage}: {command}",
                trained_at_git_sha=yaml.safe_load((run / "config.yaml").read_text())["git_sha"],
                version=version, train_split=payload["train_config"].get("train_split", "train"),
                note="fp16 copy of the run's last.pt; loads as float32")
    if "validation" in rmeta:
        meta["validation"] = rmeta["validation"]
if evaldir:
    metrics = {}
    for n in ("synthetic-photo", "synthetic-layered", "real-motorcycle"):
        r = json.loads((evaldir / n / "results.json").read_text())
        s = next(v["summary"] for k, v in r["methods"].items() if k.startswith("MAFNet"))
        metrics[n] = {k: round(s[k], 2) for k in ("epe", "bad1", "bad2", "bad3", "density")}
    meta["metrics"] = {"command": "mafnet eval --dataset NAME", **metrics}
save_checkpoint(model, out, half=True, metadata=meta)
print("saved", out, {k: meta[k] for k in ("version", "steps", "steps_total", "wall_time_s", "seed")})
