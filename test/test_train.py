"""Training: the loss goes down, resume is exact, and DDP (gloo, 2 processes) agrees with 1 process."""
import dataclasses
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
import yaml

from mafnet_ros.checkpoint import CheckpointError, read_checkpoint
from mafnet_ros.inference import cpu_has_bf16
from mafnet_ros.data import SyntheticStereo
from mafnet_ros.data.synthetic import DATA_VERSION
from mafnet_ros.model import MAFNet, MAFNetConfig, loss_pixel_counts, mafnet_loss
from mafnet_ros.train import (PRESETS, StepSampler, TrainConfig, build_parser, build_training_data,
                              build_validation_data, forget_validation_after, resolve_config, train, validate)

TINY = dict(datasets=["synthetic-mixed"], synthetic_size=[96, 160], crop=[64, 128], batch_size=2, workers=0,
            val_every=0, log_every=1, ckpt_every=2, keep_every=0, lr=1e-3, warmup_fraction=0.1, amp=False)


def test_step_sampler_is_a_pure_function_of_step_and_rank():
    full = list(StepSampler(10, 4, 1, 0, seed=3, start_step=0, steps=5))
    resumed = list(StepSampler(10, 4, 1, 0, seed=3, start_step=2, steps=5))
    assert full[2:] == resumed
    r0 = list(StepSampler(10, 2, 2, 0, seed=3, start_step=0, steps=5))
    r1 = list(StepSampler(10, 2, 2, 1, seed=3, start_step=0, steps=5))
    assert [a + b for a, b in zip(r0, r1)] == full  # the ranks split the global batch
    keys = [k for b in full for k in b]
    assert sorted(keys[:10]) == list(range(10))  # one epoch is a permutation
    assert sorted(keys[10:20]) == list(range(10, 20))  # the next: the same pairs, keyed as epoch 1 (fresh augmentation)


def test_step_sampler_with_dataset_weights():
    """A 10-pair set beside a 1000-pair one, weighted 1:1: drawn about equally, not 1:100; still a pure
    function of the step (resume), keys decode to pairs of the concatenation, each draw its own key."""
    args = dict(length=1010, local_batch=8, world=1, rank=0, seed=4, part_lengths=[10, 1000], weights=[1, 1])
    full = [k for b in StepSampler(start_step=0, steps=500, **args) for k in b]
    assert full[800:] == [k for b in StepSampler(start_step=100, steps=500, **args) for k in b]
    index = [k % 1010 for k in full]
    assert 0.45 < np.mean([i < 10 for i in index]) < 0.55
    assert len(set(full)) == len(full)
    assert not any(k % 1010 < 10 for b in StepSampler(start_step=0, steps=500, **{**args, "weights": [0, 1]})
                   for k in b)
    with pytest.raises(ValueError, match="2 dataset weights for 1"):
        StepSampler(10, 2, 1, 0, 0, 0, 5, part_lengths=[10], weights=[1, 2])


def test_mixed_training_data_draws_fresh_augmentations(tmp_path):
    """KITTI 2012 + 2015 as the kitti-finetune preset mixes them: the two fixtures hold the same pixels, yet
    their pairs augment differently, and a pair augments differently in its next epoch."""
    from test_data_readers import _kitti_fixture

    _kitti_fixture(tmp_path / "k12", "colored_0", "colored_1", "disp_occ", "disp_noc")
    _kitti_fixture(tmp_path / "k15", "image_2", "image_3", "disp_occ_0", "disp_noc_0", "obj_map")
    cfg = TrainConfig(datasets=["kitti2012", "kitti2015"], root=f"{tmp_path / 'k12'},{tmp_path / 'k15'}",
                      train_split="all", crop=[4, 8])
    ts = build_training_data(cfg)
    assert len(ts) == 12
    first = [ts[i]["left"] for i in range(12)]
    assert not torch.equal(first[0], first[6])  # same image, other dataset: its own draw
    assert not torch.equal(ts[12]["left"], first[0])  # epoch 1 of pair 0
    assert torch.equal(build_training_data(cfg)[12]["left"], ts[12]["left"])  # deterministic

    # validation watches each benchmark's held-out pairs (every 5th: 2 of 6) beside the synthetic families
    held_out = dataclasses.replace(cfg, train_split="train", val_samples=8, val_size=[64, 96])
    sets = build_validation_data(held_out)
    assert sorted(sets) == ["kitti2012", "kitti2015", "layered", "photo"]
    assert [s["name"] for s in sets["kitti2015"]] == ["training/000000_10", "training/000005_10"]
    res = validate(MAFNet(MAFNetConfig(variant="mafnet")), sets, 192)
    assert {"kitti2012", "kitti2015", "layered", "photo"} <= set(res) and np.isfinite(res["kitti2015"]["epe"])
    assert sorted(build_validation_data(cfg)) == ["layered", "photo"]  # train_split all: nothing held out


def test_large_disparity_and_floor_fractions_reach_the_training_scenes_only(monkeypatch):
    """--large-disparity-fraction and --floor-fraction shape the synthetic training scenes; validation keeps the
    generator's default distribution (it measures the same thing in every run)."""
    import mafnet_ros.data as data

    made = []

    class Recording(data.SyntheticStereo):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            made.append((self.split, self.large_disparity_fraction, self.floor_fraction))

        def preload(self):
            return self

    monkeypatch.setattr(data, "SyntheticStereo", Recording)
    cfg = resolve_config(build_parser().parse_args(["--preset", "synthetic-cpu", "--large-disparity-fraction", "0.3",
                                                    "--floor-fraction", "0.25"]))
    assert cfg.large_disparity_fraction == 0.3 and cfg.floor_fraction == 0.25
    build_training_data(cfg)
    build_validation_data(cfg)
    assert made == [("train", 0.3, 0.25), ("val", 0.0, 0.0), ("val", 0.0, 0.0)]
    # build_dataset's synthetic names train on the generator with the run's settings too (they got its
    # defaults: seed 0, 256x512), and add no validation set beside the two families'
    made.clear()
    one = resolve_config(build_parser().parse_args(["--preset", "synthetic-cpu", "--datasets", "synthetic-photo",
                                                    "--seed", "7", "--large-disparity-fraction", "0.3"]))
    assert build_training_data(one).base.family == "photo" and build_training_data(one).base.seed == 7
    assert sorted(build_validation_data(one)) == ["layered", "photo"]


def test_config_layers_and_presets(tmp_path):
    (tmp_path / "c.yaml").write_text("lr: 0.0001\nsteps: 77\n")
    args = build_parser().parse_args(["--preset", "sceneflow", "--config", str(tmp_path / "c.yaml"), "--steps", "5"])
    cfg = resolve_config(args)
    assert cfg.steps == 5 and cfg.lr == 1e-4 and cfg.batch_size == PRESETS["sceneflow"]["batch_size"]
    assert PRESETS["sceneflow"]["steps"] == 200_000 and PRESETS["kitti-finetune"]["steps"] == 50_000
    # KITTI fine-tuning holds out the pairs `mafnet eval` scores by default; "all" on request
    with pytest.raises(SystemExit, match="pass --init CHECKPOINT"):  # fine-tuning random weights: a slip
        resolve_config(build_parser().parse_args(["--preset", "kitti-finetune"]))
    ft = ["--preset", "kitti-finetune", "--init", "sf.pt"]
    kitti = resolve_config(build_parser().parse_args(ft))
    assert kitti.train_split == "train" and kitti.datasets == ["kitti2012", "kitti2015"]
    assert kitti.lr == 8e-4  # the paper's one maximum lr (Sec. 3.1), for fine-tuning too
    assert resolve_config(build_parser().parse_args([*ft, "--train-split", "all"])).train_split == "all"
    # CUDA autocast dtype: fp16 (with the loss scaler) unless asked; anything else is refused, from a flag or a file
    assert cfg.cuda_amp_dtype == "fp16"
    assert resolve_config(build_parser().parse_args(["--cuda-amp-dtype", "bf16"])).cuda_amp_dtype == "bf16"
    weighted = resolve_config(build_parser().parse_args([*ft, "--dataset-weights", "1,3"]))
    assert weighted.dataset_weights == [1.0, 3.0]
    with pytest.raises(SystemExit, match="one weight >= 0 per dataset"):
        resolve_config(build_parser().parse_args([*ft, "--dataset-weights", "1"]))
    # a run's own config.yaml (it adds git_sha and world_size) is taken back by --config
    (tmp_path / "run.yaml").write_text("steps: 9\ngit_sha: abc123\nworld_size: 2\n")
    assert resolve_config(build_parser().parse_args(["--config", str(tmp_path / "run.yaml")])).steps == 9
    for flag in ("--log-every", "--ckpt-every"):  # a modulus each step: 0 crashed after the first step
        with pytest.raises(SystemExit, match="must be >= 1"):
            resolve_config(build_parser().parse_args([flag, "0"]))
    (tmp_path / "bad.yaml").write_text("cuda_amp_dtype: fp32\n")
    with pytest.raises(SystemExit, match="fp16 or bf16"):
        resolve_config(build_parser().parse_args(["--config", str(tmp_path / "bad.yaml")]))


@pytest.mark.parametrize("cpu_bf16,unimodal", [(False, 0.0), (False, 0.1), pytest.param(True, 0.0, marks=pytest.mark.skipif(
    not cpu_has_bf16(), reason="no native bf16 on this CPU"))])
def test_short_training_run_lowers_the_loss(tmp_path, cpu_bf16, unimodal):
    """Also with the optional two-hot term beside Eq. (3) (--unimodal-weight), which the run's config records."""
    torch.set_num_threads(1)
    cfg = TrainConfig(out=str(tmp_path / "run"), steps=40,
                      **{**TINY, "lr": 2e-3, "cpu_bf16": cpu_bf16, "unimodal_weight": unimodal})
    summary = train(cfg, progress=False)
    saved = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())
    assert saved["unimodal_weight"] == unimodal
    losses = np.array(summary["losses"])
    assert summary["step"] == 40
    meta = read_checkpoint(tmp_path / "run" / "last.pt")["metadata"]
    assert meta["train_split"] == "train" and meta["training_data"] == cfg.datasets
    assert losses[-10:].mean() < 0.8 * losses[:5].mean(), (losses[:5], losses[-10:])
    assert (tmp_path / "run" / "last.pt").is_file() and (tmp_path / "run" / "config.yaml").is_file()


def test_resume_gives_the_same_state_as_an_uninterrupted_run(tmp_path):
    torch.set_num_threads(1)
    cfg = {**TINY, "val_every": 2, "val_samples": 1, "val_size": [64, 128]}  # validation in the loop too
    full = train(TrainConfig(out=str(tmp_path / "a"), steps=4, **cfg), progress=False)
    train(TrainConfig(out=str(tmp_path / "b"), steps=4, **cfg), progress=False, stop_after=2)
    # "interrupted" after step 2: resume the same run directory up to step 4
    resumed = train(TrainConfig(out=str(tmp_path / "b"), steps=4, **cfg), progress=False)
    assert resumed["losses"] == full["losses"][2:]
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=True)
    for k in a["state_dict"]:
        assert torch.equal(a["state_dict"][k], b["state_dict"][k]), k
    # each checkpoint carries the validation of its own step; the resumed run validated each step once
    vals = [[json.loads(l) for l in (tmp_path / r / "val.jsonl").read_text().splitlines()] for r in "ab"]
    assert [v["step"] for v in vals[1]] == [2, 4] and vals[0] == vals[1]
    assert a["metadata"]["validation"] == b["metadata"]["validation"] == vals[0][-1]
    # stopped after validating step 4 but before saving it: resuming from step 2 forgets that line
    (tmp_path / "b" / "val.jsonl").write_text("".join(json.dumps(v) + "\n" for v in vals[0]))
    forget_validation_after(tmp_path / "b" / "val.jsonl", 2)
    assert [json.loads(l)["step"] for l in (tmp_path / "b" / "val.jsonl").read_text().splitlines()] == [2]
    # killed mid-append: the cut line goes too (it made every resume fail on its JSON)
    (tmp_path / "b" / "val.jsonl").write_text(json.dumps(vals[0][0]) + "\n" + json.dumps(vals[0][1])[:20])
    forget_validation_after(tmp_path / "b" / "val.jsonl", 4)
    assert [json.loads(l)["step"] for l in (tmp_path / "b" / "val.jsonl").read_text().splitlines()] == [2]


def test_resume_refuses_a_changed_schedule(tmp_path):
    """OneCycleLR keeps its saved length and peak: a longer --steps used to crash past the old end."""
    torch.set_num_threads(1)
    train(TrainConfig(out=str(tmp_path / "r"), steps=2, **TINY), progress=False)
    with pytest.raises(SystemExit, match=r"steps 2 -> 300.*--init"):
        train(TrainConfig(out=str(tmp_path / "r"), steps=300, **TINY), progress=False)
    with pytest.raises(SystemExit, match=r"lr 0.001 -> 0.0001"):
        train(TrainConfig(out=str(tmp_path / "r"), steps=2, **{**TINY, "lr": 1e-4}), progress=False)
    # how often it reports may change
    assert train(TrainConfig(out=str(tmp_path / "r"), steps=2, **{**TINY, "log_every": 5}), progress=False)["step"] == 2
    # a key added to TrainConfig after the run started: the run trained with its default
    ckpt = torch.load(tmp_path / "r" / "last.pt", weights_only=False)
    ckpt["train_config"].pop("jpeg_prob")
    torch.save(ckpt, tmp_path / "r" / "last.pt")
    with pytest.raises(SystemExit, match=r"jpeg_prob 0.0 -> 0.2"):
        train(TrainConfig(out=str(tmp_path / "r"), steps=2, **{**TINY, "jpeg_prob": 0.2}), progress=False)
    # a run on synthetic data that this code renders differently (checkpoints before the version: 1)
    ckpt.pop("data_version")
    torch.save(ckpt, tmp_path / "r" / "last.pt")
    with pytest.raises(SystemExit, match=rf"synthetic data version 1; this code renders version {DATA_VERSION}"):
        train(TrainConfig(out=str(tmp_path / "r"), steps=2, **TINY), progress=False)
    # both: the version first (no settings would resume it; the settings' advice would mislead)
    with pytest.raises(SystemExit, match=r"synthetic data version 1"):
        train(TrainConfig(out=str(tmp_path / "r"), steps=2, **{**TINY, "jpeg_prob": 0.2}), progress=False)


def test_a_non_finite_gradient_is_skipped_not_applied(tmp_path, monkeypatch):
    import mafnet_ros.train as tr

    torch.set_num_threads(1)
    real, calls, bad = tr.mafnet_loss, [], set(range(1, 100))

    def loss_with_nan(*a, **k):
        calls.append(1)
        loss, terms = real(*a, **k)
        return (loss * float("nan"), terms) if len(calls) in bad else (loss, terms)

    # a NaN pixel in step 2's batch: the forward's NaN reaches BatchNorm's running stats, the loss,
    # the gradient; the step is skipped and the stats restored
    from mafnet_ros.data import TrainingSet

    item, fetched = TrainingSet.__getitem__, []

    def nan_in_step_2(self, key):
        fetched.append(key)
        sample = item(self, key)
        if len(fetched) in (3, 4):  # batch 2, no workers
            sample["left"][0, 0, 0] = float("nan")
        return sample

    monkeypatch.setattr(TrainingSet, "__getitem__", nan_in_step_2)
    summary = train(TrainConfig(out=str(tmp_path / "n"), steps=3, **TINY), progress=False)
    assert summary["step"] == 3 and summary["skipped_steps"] == 1
    state = read_checkpoint(tmp_path / "n" / "last.pt")["state_dict"]
    assert all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())
    monkeypatch.setattr(TrainingSet, "__getitem__", item)
    monkeypatch.setattr(tr, "mafnet_loss", loss_with_nan)
    # a run that keeps producing them stops, its last checkpoint intact
    monkeypatch.setattr(tr, "MAX_NONFINITE_STEPS", 2)
    with pytest.raises(SystemExit, match="2 steps in a row"):
        train(TrainConfig(out=str(tmp_path / "d"), steps=5, **TINY), progress=False)


def test_tensorboard_has_one_point_per_step_after_a_resume(tmp_path):
    event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    import shutil

    torch.set_num_threads(1)
    cfg = TrainConfig(out=str(tmp_path / "t"), steps=4, **{**TINY, "keep_every": 2})
    train(cfg, progress=False)
    shutil.copy(tmp_path / "t" / "step_0000002.pt", tmp_path / "t" / "last.pt")  # killed after step 2's save
    time.sleep(1.1)  # event files sort by their second: the resumed run's must come after
    train(cfg, progress=False)
    acc = event_accumulator.EventAccumulator(str(tmp_path / "t" / "tb"))
    acc.Reload()
    assert [e.step for e in acc.Scalars("train/loss")] == [1, 2, 3, 4]


def test_training_without_tensorboard_says_so(tmp_path, monkeypatch, capsys):
    """Without TensorBoard the run trains and checkpoints and says why there are no event files
    (it used to be silent)."""
    torch.set_num_threads(1)
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import raises ImportError
    train(TrainConfig(out=str(tmp_path / "t"), steps=2, **TINY), progress=False)
    assert "TensorBoard is not installed" in capsys.readouterr().err
    assert (tmp_path / "t" / "last.pt").is_file() and not (tmp_path / "t" / "tb").exists()


def test_a_signal_stops_after_the_step_with_a_checkpoint(tmp_path):
    """Ctrl-C (SIGINT) or SIGTERM: the step in progress finishes, last.pt holds it, the run resumes."""
    import signal

    args = ["--datasets", "synthetic-mixed", "--synthetic-size", "96", "160", "--crop", "64", "128",
            "--batch-size", "2", "--workers", "1", "--val-every", "0", "--log-every", "1", "--steps", "500",
            "--ckpt-every", "100", "--keep-every", "0", "--no-amp", "--no-progress", "--num-threads", "1",
            "--out", str(tmp_path / "s")]
    proc = subprocess.Popen([sys.executable, "-m", "mafnet_ros.train", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    for line in proc.stdout:
        if line.startswith("step 3/"):
            proc.send_signal(signal.SIGINT)
            break
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGINT, err[-2000:]
    step = read_checkpoint(tmp_path / "s" / "last.pt")["step"]
    assert 3 <= step < 100 and f"stopped by a signal after step {step}" in err
    assert json.loads(out.strip().splitlines()[-1])["step"] == step
    resumed = run_cli(args + ["--stop-after", str(step + 2)])
    assert resumed["step"] == step + 2


def test_sigterm_to_the_process_group_still_checkpoints(tmp_path):
    """`timeout`, systemd and Slurm signal the whole group: the DataLoader worker must not die of it
    (it did, and the run crashed without its checkpoint)."""
    import signal

    args = ["--datasets", "synthetic-mixed", "--synthetic-size", "96", "160", "--crop", "64", "128",
            "--batch-size", "2", "--workers", "1", "--val-every", "0", "--log-every", "1", "--steps", "500",
            "--ckpt-every", "100", "--keep-every", "0", "--no-amp", "--no-progress", "--num-threads", "1",
            "--out", str(tmp_path / "g")]
    proc = subprocess.Popen([sys.executable, "-m", "mafnet_ros.train", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
                            start_new_session=True)
    for line in proc.stdout:
        if line.startswith("step 2/"):
            os.killpg(proc.pid, signal.SIGTERM)
            break
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert 2 <= read_checkpoint(tmp_path / "g" / "last.pt")["step"] < 100


def test_cli_user_errors_are_one_line(tmp_path, capsys, monkeypatch):
    """Bad settings, a missing --root or --init, another variant's --init, no such device: one line,
    exit 2, nothing written."""
    from mafnet_ros.train import main

    monkeypatch.delenv("MAFNET_TRACEBACK", raising=False)

    out = tmp_path / "o"
    base = ["--steps", "3", "--out", str(out), "--no-progress"]
    save_checkpoint = __import__("mafnet_ros.checkpoint", fromlist=["save_checkpoint"]).save_checkpoint
    other = save_checkpoint(MAFNet(MAFNetConfig(variant="baseline")), tmp_path / "baseline.pt")
    for extra, reason in [
            (["--lr", "-1"], "--lr -1.0 must be > 0"), (["--batch-size", "0"], "must be >= 1"),
            (["--steps", "0"], "must be >= 1"), (["--warmup-fraction", "2"], "--warmup-fraction 2.0"),
            (["--crop", "100", "100"], "multiples of 32"),
            (["--preset", "synthetic-cpu", "--crop", "512", "1024"], "larger than the synthetic scenes"),
            (["--train-split", "bogus"], "--train-split 'bogus'"),
            (["--datasets", "sceneflow"], "needs root="), (["--datasets", "foo"], "unknown dataset"),
            (["--datasets", "kitti2015", "--root", str(tmp_path / "none")], "no KITTI 2015 found"),
            (["--init", str(tmp_path / "missing.pt")], "does not exist"),
            (["--variant", "mafnet", "--init", str(other)], "holds a baseline network"),
            (["--device", "foo"], "unsupported device 'foo'"),
            (["--config", str(tmp_path / "none.yaml")], "none.yaml"),
            (["--stop-after", "0"], "--stop-after 0 must be >= 1"),
            (["--large-disparity-fraction", "1.5"], "--large-disparity-fraction 1.5 must be in [0, 1]"),
            (["--floor-fraction", "-1"], "--floor-fraction -1.0 must be in [0, 1]"),
            (["--unimodal-weight", "-0.1"], "--unimodal-weight -0.1 must be a finite number >= 0")]:
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err
        assert reason in err and "Traceback" not in err, (extra, err)
    assert not (out / "last.pt").exists()


def test_cli_traceback_on_request(tmp_path, monkeypatch):
    """MAFNET_TRACEBACK=1: the error is raised (its traceback printed) instead of one line."""
    from mafnet_ros.train import main

    monkeypatch.setenv("MAFNET_TRACEBACK", "1")
    with pytest.raises(CheckpointError, match="missing.pt"):
        main(["--steps", "3", "--out", str(tmp_path / "o"), "--no-progress", "--init", str(tmp_path / "missing.pt")])


def test_another_init_with_an_existing_run_is_refused(tmp_path):
    """--init X --out DIR where DIR holds a run started from elsewhere: a new run was meant, not a
    resume that silently ignores X."""
    save_checkpoint = __import__("mafnet_ros.checkpoint", fromlist=["save_checkpoint"]).save_checkpoint
    a = save_checkpoint(MAFNet(MAFNetConfig()), tmp_path / "a.pt")
    b = save_checkpoint(MAFNet(MAFNetConfig()), tmp_path / "b.pt")
    train(TrainConfig(out=str(tmp_path / "r"), steps=2, init=str(a), **TINY), progress=False, stop_after=1)
    with pytest.raises(SystemExit, match="init"):
        train(TrainConfig(out=str(tmp_path / "r"), steps=2, init=str(b), **TINY), progress=False)
    assert train(TrainConfig(out=str(tmp_path / "r"), steps=2, init=str(a), **TINY), progress=False)["step"] == 2


def test_a_start_drops_validation_of_a_run_that_never_checkpointed(tmp_path):
    """An --out whose first run died before its first checkpoint: started again, its val.jsonl does
    not keep lines of weights that no longer exist."""
    out = tmp_path / "r"
    out.mkdir()
    (out / "val.jsonl").write_text('{"step": 500, "photo/epe": 9.9}\n')
    train(TrainConfig(out=str(out), steps=1, **TINY), progress=False)
    assert "9.9" not in (out / "val.jsonl").read_text()


def run_cli(args, env_extra=None, nproc=None):
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env_extra or {})}
    cmd = [sys.executable, "-m", "mafnet_ros.train"] if nproc is None else [
        sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}", "-m", "mafnet_ros.train"]
    r = subprocess.run(cmd + args, capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = [l for l in r.stdout.splitlines() if l.startswith("{")]
    return json.loads(lines[-1]) | {"stderr": r.stderr}


def test_ddp_two_processes_match_one_process(tmp_path, monkeypatch):
    """gloo, 2 ranks x batch 1 vs 1 rank x batch 2, same seed and samples (sparse KITTI 2015 GT).

    Tolerance: the first-step losses agree within 10 % (relative) — they see the same pixels and
    weights, but BatchNorm normalises with per-rank statistics (batch 1 vs 2), the one intended
    difference. After 3 steps both ranks hold identical weights (DDP averages gradients), and
    those of a one-process replica of the 3 DDP steps (within 0.1 % of the weights' change), in
    which each loss term is the mean over the global batch's valid pixels, not each rank's own.
    """
    # KITTI-like sparse GT, of a density that differs per pair (90 % to 15 %): the ranks' valid-pixel
    # counts differ, as on real KITTI, so that a per-rank mean would be a different gradient
    from test_evaluate import kitti_sample, write_kitti2015

    pairs = [kitti_sample(i) for i in range(6)]
    for i, (pair, density) in enumerate(zip(pairs, (0.9, 0.15, 0.6, 0.25, 0.8, 0.4))):
        keep = np.random.default_rng(50 + i).random(pair["valid"].shape) < density
        pair["valid"], pair["noc"] = pair["valid"] & keep, pair["noc"] & keep
    write_kitti2015(tmp_path / "k15", pairs)
    common = ["--datasets", "kitti2015", "--root", str(tmp_path / "k15"), "--train-split", "all",
              "--crop", "64", "128", "--batch-size", "2", "--workers", "0", "--val-every", "0", "--log-every",
              "1", "--steps", "3", "--ckpt-every", "100", "--keep-every", "0", "--no-amp", "--no-progress",
              "--num-threads", "1"]
    ddp = run_cli(common + ["--out", str(tmp_path / "ddp")], nproc=2)
    single = run_cli(common + ["--out", str(tmp_path / "single")])
    assert ddp["world"] == 2 and single["world"] == 1
    # per-rank BatchNorm is said once (rank 0), and not in one process
    assert ddp["stderr"].count("BatchNorm statistics are per rank (1 of the global batch 2 each)") == 1, ddp["stderr"]
    assert "BatchNorm" not in single["stderr"]
    assert ddp["rank_weight_max_abs_diff"] == 0.0
    assert abs(ddp["first_losses"][0] - single["first_losses"][0]) / single["first_losses"][0] < 0.10, (
        ddp["first_losses"], single["first_losses"])
    # The weights after 3 steps: what DDP must compute, re-computed here in one process (each rank's
    # half with its own BatchNorm statistics, gradients averaged, clipped, one AdamW step). One
    # process at batch 2 is no oracle for that: with batch 1 per rank BatchNorm changes the gradient
    # itself (measured: cosine 0.18 with the batch-2 gradient), though not the first loss (< 0.2 %).
    from mafnet_ros.train import build_training_data, make_optimizer, set_seed

    cfg = resolve_config(build_parser().parse_args(common + ["--out", str(tmp_path / "oracle")]))
    cl = torch.channels_last  # as train() runs: at batch 1 per rank the layout alone moves gradients by ~7 %
    data = build_training_data(cfg)

    def flat(model) -> torch.Tensor:
        return torch.cat([p.detach().flatten() for p in model.parameters()])

    first_terms = {}  # the first step's loss terms, averaged over the two ranks (what DDP logs)

    def replica(global_mean: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """(initial, final) weights of the 3 steps, recomputed in this process."""
        set_seed(cfg.seed)
        model = MAFNet(MAFNetConfig(variant=cfg.variant, max_disparity=cfg.max_disparity)).to(memory_format=cl)
        w0 = flat(model).clone()
        opt, sched = make_optimizer(model, cfg)
        ranks = [iter(StepSampler(len(data), 1, 2, r, cfg.seed, 0, cfg.steps)) for r in range(2)]
        for _ in range(cfg.steps):
            opt.zero_grad()
            batches = [torch.utils.data.default_collate([data[k] for k in next(sampler)]) for sampler in ranks]
            # the global batch's valid pixels, split evenly over the 2 ranks (train()'s all-reduce / world)
            counts = sum(loss_pixel_counts(b["disparity"], b["valid"], cfg.max_disparity) for b in batches) / 2
            for b in batches:
                out = model(b["left"].contiguous(memory_format=cl), b["right"].contiguous(memory_format=cl))
                loss, terms = mafnet_loss(out, b["disparity"], b["valid"], cfg.max_disparity, cfg.lambda0,
                                          cfg.lambda1, pixel_counts=counts if global_mean else None)
                (loss / 2).backward()
                if global_mean and sched.last_epoch == 0:
                    for k, v in terms.items():
                        first_terms[k] = first_terms.get(k, 0.0) + float(v) / 2
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            sched.step()
        return w0, flat(model)

    w0, expected = replica(global_mean=True)
    got = MAFNet(MAFNetConfig(variant=cfg.variant, max_disparity=cfg.max_disparity))
    got.load_state_dict(read_checkpoint(tmp_path / "ddp" / "last.pt")["state_dict"])
    got = flat(got)
    rel = float((got - expected).norm() / (expected - w0).norm())
    assert rel < 1e-3, rel  # of the 3 steps' weight change (float32 rounding: measured 0 after one step)
    # each rank's own mean (its own valid-pixel count) is a different gradient, which this test sees
    _, per_rank = replica(global_mean=False)
    assert float((got - per_rank).norm() / (per_rank - w0).norm()) > 10 * max(rel, 1e-4)
    # what rank 0 logs is the global batch's loss and terms, not its own half's
    assert abs(ddp["first_losses"][0] - first_terms["loss"]) < 1e-4 * first_terms["loss"]
    event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    acc = event_accumulator.EventAccumulator(str(tmp_path / "ddp" / "tb"))
    acc.Reload()
    for k in ("loss_d0", "loss_d1"):
        logged = acc.Scalars(f"train/{k}")[0]
        assert logged.step == 1 and abs(logged.value - first_terms[k]) < 1e-4 * first_terms[k], (k, logged, first_terms)


def test_sync_bn_without_cuda_is_said_not_silent(tmp_path, capsys):
    """--sync-bn on CPU cannot synchronise BatchNorm (SyncBatchNorm needs NCCL): the run says so."""
    train(TrainConfig(out=str(tmp_path / "r"), steps=1, sync_bn=True, **TINY), progress=False)
    assert "--sync-bn is CUDA-only" in capsys.readouterr().err


def test_one_cycle_schedule_peaks_after_the_warm_up_and_ends_at_its_floor():
    """Sec. 3.1's one-cycle: the peak lr at warmup_fraction of the steps, then down to lr / 2.5e5 as the
    last step ends (it was built for steps + 100 and ended 1200 steps at 7.8 % of the peak)."""
    from mafnet_ros.train import make_optimizer

    for steps, warmup in ((100, 0.1), (1200, 0.03)):
        opt, sched = make_optimizer(torch.nn.Linear(2, 2), TrainConfig(steps=steps, lr=1e-3, warmup_fraction=warmup))
        applied = []
        for _ in range(steps):
            applied.append(opt.param_groups[0]["lr"])
            opt.step()
            sched.step()
        assert abs(max(range(steps), key=applied.__getitem__) - warmup * steps) <= 1
        assert applied[-1] < 0.012 * max(applied) and min(applied) > 0
        assert opt.param_groups[0]["lr"] == pytest.approx(1e-3 / 2.5e5)


def test_config_file_floats_without_a_dot(tmp_path):
    """`lr: 4e-4` in a --config file (PyYAML reads it as a string) is the float the paper writes; a
    value that is no number is one line naming the key, not a TypeError."""
    f = tmp_path / "c.yaml"
    f.write_text("lr: 4e-4\nweight_decay: 1e-4\ngrad_clip: 1\nsteps: 10\n")
    cfg = resolve_config(build_parser().parse_args(["--config", str(f), "--out", str(tmp_path / "o")]))
    assert (cfg.lr, cfg.weight_decay, cfg.grad_clip) == (4e-4, 1e-4, 1.0) and isinstance(cfg.grad_clip, float)
    f.write_text("lr: fast\n")
    with pytest.raises(SystemExit, match=r"c\.yaml: lr 'fast' is not a number"):
        resolve_config(build_parser().parse_args(["--config", str(f), "--out", str(tmp_path / "o")]))


def test_validation_leaves_malloc_alone(tmp_path):
    """Training keeps glibc's malloc defaults (mafnet_ros.memory), and so does its validation's
    estimator: it used to switch the whole training process to keeping its peak heap."""
    script = f"""
import mafnet_ros.memory as memory
from mafnet_ros.train import TrainConfig, train
cfg = dict({TINY!r}, val_every=1, val_samples=1, val_size=[64, 128])
train(TrainConfig(out={str(tmp_path / "r")!r}, steps=1, **cfg), progress=False)
assert __import__("pathlib").Path({str(tmp_path / "r" / "val.jsonl")!r}).is_file(), "no validation ran"
print("retained", memory._retained)
"""
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600,
                       env={**os.environ, "OMP_NUM_THREADS": "1", "MAFNET_RETAIN_FREED_MEMORY": "1"})
    assert r.returncode == 0, r.stderr[-2000:]
    assert "retained None" in r.stdout, r.stdout
