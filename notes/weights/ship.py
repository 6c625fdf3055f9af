"""Ship a run's last.pt as the default weights (fp16, metadata carried over from the shipped file).

    .venv/bin/python notes/weights/ship.py RUN OUT STAGE VERSION "COMMAND" [EVALDIR]

RUN: the run directory (last.pt, config.yaml); OUT: where to write (a candidate first, e.g.
/tmp/cand.pt; mafnet_ros/weights/mafnet.pt once judged better); EVALDIR: judge.sh's folder of
the candidate's `mafnet eval` results, whose summaries become the metadata's metrics.

RUN may instead be a `mafnet average` file (v1.6 on): of its ``averaged_from`` training
checkpoints, the latest of each run counts as a stage run after the shipped file (v1.6: stages 17
and 18, 18 started from 17's last.pt), so those steps and wall times are added (several files of
one run count once); COMMAND is then the `mafnet average` command line and STAGE a label.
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
    runs = {}
    for entry in ameta["averaged_from"]:
        if "step" in entry and entry["step"] > runs.get(entry["run"], {"step": -1})["step"]:
            runs[entry["run"]] = entry
    stages = sorted(runs.values(), key=lambda e: e["seed"])
    steps = sum(e["step"] for e in stages)
    meta.update(steps=steps, steps_total=prev["steps_total"] + steps,
                wall_time_s=round(prev["wall_time_s"] + sum(e["wall_time_s"] for e in stages), 1),
                seed=[e["seed"] for e in stages],  # the seeds of the stages it adds
                averaged_from=ameta["averaged_from"], batchnorm_statistics=ameta["batchnorm_statistics"],
                bn_seed=ameta["bn_seed"],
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
    for k in ("averaged_from", "batchnorm_statistics", "bn_seed", "averaged_at_git_sha"):
        meta.pop(k, None)  # a shipped average's fields (v1.6) say nothing of a run's last.pt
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
