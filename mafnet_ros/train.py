"""`mafnet train`: the paper's training recipe (Sec. 3.1) on CPU, one GPU, or many via torchrun + DDP.

Recipe: AdamW, one-cycle learning rate with warm-up (max lr 8e-4), Eq. (3) loss with
lambda_0 = 0.3, lambda_1 = 1.0, random 256x512 crops, gradient clipping. Presets:
``sceneflow`` (200k steps, batch 16), ``kitti-finetune`` (50k steps on KITTI 2012 + 2015 from a
checkpoint; on the "train" split, which holds out every 5th pair for ``mafnet eval``: add
``--train-split all`` to train on every pair as the paper does for a benchmark submission) and ``synthetic-cpu`` (the shipped weights: the synthetic generator on a CPU).

The configuration is data: defaults < preset < ``--config`` YAML file < command-line flags. The
resolved configuration and the git SHA are written next to the checkpoints.

Resuming is exact: a checkpoint holds model, optimizer, scheduler, step and RNG states, and the
data order is a pure function of (seed, step, rank), so an interrupted run resumed from its last
checkpoint continues with the same batches as an uninterrupted one.

Multi-GPU / multi-node: launch with ``torchrun --nproc_per_node N -m mafnet_ros.train ...``;
``--batch-size`` is the global batch, split over ranks. BatchNorm statistics are per rank
(SyncBatchNorm with ``--sync-bn`` on CUDA).
"""
from __future__ import annotations

if __name__ == "__main__":  # python -m mafnet_ros.train (torchrun): before torch loads, as `mafnet train` does
    from mafnet_ros.openmp import limit_spinning

    limit_spinning()

import argparse
import dataclasses
import json
import math
import os
import random
import signal
import sys
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import yaml
from torch.utils.data import ConcatDataset, DataLoader, Sampler

from .cli import SizeAction
from .checkpoint import git_sha, read_checkpoint, save_checkpoint, strip_wrapper_prefixes, unwrap
from .data.synthetic import DATA_VERSION
from .inference import cpu_has_bf16
from .model import MAFNet, MAFNetConfig, loss_pixel_counts, mafnet_loss


@dataclass
class TrainConfig:
    """Everything a training run depends on (written to ``config.yaml`` in the run directory)."""

    out: str = "runs/mafnet"
    variant: str = "mafnet"
    max_disparity: int = 192
    datasets: list = field(default_factory=lambda: ["synthetic-mixed"])
    dataset_weights: list = field(default_factory=list)  # [] = each pair equally often; else one weight per dataset
    root: str = ""
    train_split: str = "train"  # "all": every training pair, no held-out val (a benchmark submission)
    steps: int = 200_000
    batch_size: int = 16
    crop: list = field(default_factory=lambda: [256, 512])
    synthetic_size: list = field(default_factory=lambda: [320, 640])
    photo_fraction: float = 0.7
    large_disparity_fraction: float = 0.0  # synthetic scenes reaching past max_disparity / 2 (SyntheticStereo)
    floor_fraction: float = 0.0  # synthetic scenes given a weakly textured ground plane (SyntheticStereo)
    jpeg_prob: float = 0.0  # share of training pairs JPEG-compressed (Augmentor): not in the paper's recipe
    lr: float = 8e-4
    weight_decay: float = 1e-4
    warmup_fraction: float = 0.01
    grad_clip: float = 1.0
    lambda0: float = 0.3
    lambda1: float = 1.0
    unimodal_weight: float = 0.0  # two-hot cross-entropy on P beside Eq. (3) (model/loss.py): not in the paper
    seed: int = 0
    init: str = ""
    workers: int = 2
    device: str = "auto"
    amp: bool = True  # autocast on CUDA, in cuda_amp_dtype
    cuda_amp_dtype: str = "fp16"  # fp16 (with GradScaler) or bf16 (no scaler: bf16 has fp32's range)
    cpu_bf16: bool = False  # bf16 autocast on CPU (where oneDNN has bf16: AMX / AVX512-BF16)
    sync_bn: bool = False
    num_threads: int = 0
    log_every: int = 20
    val_every: int = 1000
    val_samples: int = 8
    val_size: list = field(default_factory=lambda: [256, 512])
    ckpt_every: int = 200
    keep_every: int = 5000


PRESETS = {
    "sceneflow": dict(datasets=["sceneflow"], steps=200_000, batch_size=16, crop=[256, 512]),
    # the paper states one maximum lr (8e-4, the default) for both runs
    "kitti-finetune": dict(datasets=["kitti2012", "kitti2015"], steps=50_000, batch_size=16, crop=[256, 512]),
    # The shipped weights' recipe on 2 CPU cores. lr 4e-4: batch 4 instead of the paper's 16 (lr scaled
    # by sqrt(4/16)); at 8e-4 the softmax regression saturated early on this data.
    "synthetic-cpu": dict(datasets=["synthetic-mixed"], steps=6_000, batch_size=4, crop=[128, 256], lr=4e-4,
                          synthetic_size=[224, 384], workers=1, val_every=500, val_samples=8, val_size=[256, 384],
                          ckpt_every=100, keep_every=1000, warmup_fraction=0.03, jpeg_prob=0.2),
}


def config_file_values(path) -> dict:
    """A ``--config`` YAML file's keys. Numbers of float options written without a dot (``lr: 4e-4``,
    as papers write them) are floats: YAML 1.1, which PyYAML reads, takes them for strings."""
    try:
        values = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise SystemExit(f"mafnet train: --config {path}: {err}") from None
    if not isinstance(values, dict):
        raise SystemExit(f"mafnet train: --config {path}: expected a mapping of option: value")
    floats = {f.name for f in dataclasses.fields(TrainConfig) if isinstance(f.default, float)}
    for key in floats & set(values):
        if isinstance(values[key], (str, int)) and not isinstance(values[key], bool):
            try:
                values[key] = float(values[key])
            except ValueError:
                raise SystemExit(f"mafnet train: --config {path}: {key} {values[key]!r} is not a number") from None
    return values


def resolve_config(args: argparse.Namespace) -> TrainConfig:
    """defaults < preset < YAML file < explicit flags."""
    values: dict = {}
    if args.preset:
        values.update(PRESETS[args.preset])
    if args.config:
        values.update(config_file_values(args.config))
    for f in dataclasses.fields(TrainConfig):
        v = getattr(args, f.name, None)
        if v is not None:
            values[f.name] = v
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    for written in ("git_sha", "world_size"):  # what a run's config.yaml adds: --config takes that file back
        values.pop(written, None)
    unknown = set(values) - known
    if unknown:
        raise SystemExit(f"mafnet train: unknown config keys {sorted(unknown)}")
    if args.preset == "kitti-finetune" and not values.get("init"):
        raise SystemExit("mafnet train: --preset kitti-finetune fine-tunes a checkpoint (the paper: Scene Flow "
                         "first): pass --init CHECKPOINT, e.g. runs/sf/last.pt or mafnet_ros/weights/mafnet.pt")
    weights = values.get("dataset_weights") or []
    datasets = values.get("datasets") or TrainConfig().datasets
    if weights and (len(weights) != len(datasets) or min(weights) < 0 or sum(weights) <= 0):
        raise SystemExit(f"mafnet train: dataset_weights {weights} must give one weight >= 0 per dataset "
                         f"({', '.join(datasets)}), not all 0")
    if values.get("cuda_amp_dtype", "fp16") not in ("fp16", "bf16"):
        raise SystemExit(f"mafnet train: cuda_amp_dtype must be fp16 or bf16, not {values['cuda_amp_dtype']!r}")
    cfg = TrainConfig(**values)
    if why := config_problem(cfg):
        raise SystemExit(f"mafnet train: {why}")
    return cfg


def config_problem(cfg: TrainConfig) -> str | None:
    """Why these settings cannot train, or None: checked before anything is built or written."""
    if cfg.steps < 1 or cfg.batch_size < 1:
        return f"--steps {cfg.steps} and --batch-size {cfg.batch_size} must be >= 1"
    if not (cfg.lr > 0 and math.isfinite(cfg.lr)):
        return f"--lr {cfg.lr} must be > 0"
    if not 0 <= cfg.warmup_fraction < 1:
        return f"--warmup-fraction {cfg.warmup_fraction} must be in [0, 1)"
    if not cfg.grad_clip > 0 or cfg.weight_decay < 0 or cfg.workers < 0:
        return "--grad-clip must be > 0, --weight-decay and --workers >= 0"
    if cfg.log_every < 1 or cfg.ckpt_every < 1 or cfg.val_every < 0 or cfg.keep_every < 0:
        return (f"--log-every {cfg.log_every} and --ckpt-every {cfg.ckpt_every} must be >= 1, --val-every "
                f"{cfg.val_every} and --keep-every {cfg.keep_every} >= 0 (0: never)")
    h, w = cfg.crop
    if h < 32 or w < 32 or h % 32 or w % 32:
        return f"--crop {h} {w}: height and width must be multiples of 32 (the network's 1/32 stage), at least 32"
    if any(name.startswith("synthetic") for name in cfg.datasets) and (h > cfg.synthetic_size[0] or w > cfg.synthetic_size[1]):
        return (f"--crop {h} {w} is larger than the synthetic scenes ({cfg.synthetic_size[0]} x {cfg.synthetic_size[1]}, "
                f"--synthetic-size): the crop would be mostly padding")
    fractions = {"--jpeg-prob": cfg.jpeg_prob, "--photo-fraction": cfg.photo_fraction,
                 "--large-disparity-fraction": cfg.large_disparity_fraction, "--floor-fraction": cfg.floor_fraction}
    if bad := [f"{k} {v}" for k, v in fractions.items() if not 0 <= v <= 1]:
        return ", ".join(bad) + " must be in [0, 1]"
    if not (cfg.unimodal_weight >= 0 and math.isfinite(cfg.unimodal_weight)):
        return f"--unimodal-weight {cfg.unimodal_weight} must be a finite number >= 0"
    if cfg.train_split not in ("train", "all"):
        return f"--train-split {cfg.train_split!r}: use train or all"
    if cfg.max_disparity % 4 or cfg.max_disparity < 4:
        return f"--max-disparity {cfg.max_disparity} must be a positive multiple of 4 (D/4 candidates, Eq. (1))"
    return None


class StepSampler(Sampler):
    """Batch indices as a pure function of (seed, step, rank): exact resume, disjoint ranks.

    Global position p = (step * world + rank) * local_batch + j walks through a fresh permutation
    of the dataset every epoch (permutation seeded by seed + epoch). It yields `TrainingSet` keys,
    ``epoch * length + index``, so that each epoch draws fresh augmentations.

    ``weights`` (one per part of a concatenation of ``part_lengths``): position p instead draws
    part k with probability weights[k] / sum and a uniform pair of it, from
    ``default_rng([seed, p])`` (with replacement, so no epochs; key ``(p + 1) * length + index``
    keeps every draw's augmentation its own).
    """

    def __init__(self, length: int, local_batch: int, world: int, rank: int, seed: int, start_step: int, steps: int,
                 part_lengths: list | None = None, weights: list | None = None):
        self.length, self.local_batch, self.world, self.rank = length, local_batch, world, rank
        self.seed, self.start_step, self.steps = seed, start_step, steps
        self._perm_epoch, self._perm = -1, None
        self._parts = None
        if weights:
            lengths = list(part_lengths or [length])
            if len(weights) != len(lengths):
                raise ValueError(f"{len(weights)} dataset weights for {len(lengths)} datasets")
            if sum(lengths) != length:
                raise ValueError(f"part lengths {lengths} do not add up to the dataset's {length} pairs")
            w = np.asarray(weights, np.float64)
            self._parts = (w / w.sum(), np.cumsum([0] + lengths[:-1]), lengths)

    def _index(self, p: int) -> int:
        if self._parts is not None:
            prob, offsets, lengths = self._parts
            rng = np.random.default_rng([self.seed, p])
            k = int(rng.choice(len(prob), p=prob))
            return (p + 1) * self.length + int(offsets[k]) + int(rng.integers(lengths[k]))
        epoch = p // self.length
        if epoch != self._perm_epoch:
            self._perm = np.random.default_rng(self.seed + epoch).permutation(self.length)
            self._perm_epoch = epoch
        return epoch * self.length + int(self._perm[p % self.length])

    def __iter__(self):
        for step in range(self.start_step, self.steps):
            base = (step * self.world + self.rank) * self.local_batch
            yield [self._index(base + j) for j in range(self.local_batch)]

    def __len__(self) -> int:
        return max(0, self.steps - self.start_step)


def dataset_roots(cfg: TrainConfig) -> list[tuple[str, str | None]]:
    """(name, root) of each of ``cfg.datasets``: ``--root`` gives one root for all or one per dataset."""
    roots = cfg.root.split(",") if cfg.root else []
    if len(roots) > 1 and len(roots) != len(cfg.datasets):
        raise SystemExit(f"--root lists {len(roots)} roots for {len(cfg.datasets)} datasets: give one, or one per dataset")
    return [(name, roots[i] if len(roots) > 1 else (roots[0] if roots else None)) for i, name in enumerate(cfg.datasets)]


def config_from_saved(saved: dict) -> TrainConfig:
    """The TrainConfig a saved run's config (its ``config.yaml`` or a checkpoint's ``train_config``)
    describes; keys this version does not know (``git_sha``, ``world_size``, retired options) are dropped."""
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    return TrainConfig(**{k: v for k, v in saved.items() if k in known})


def synthetic_family(name: str, root: str | None) -> str | None:
    """The generator family a training dataset name draws on the fly (None: a dataset on disk):
    ``synthetic-mixed`` (train's own name) or `build_dataset`'s synthetic names without a root."""
    from .data.datasets import SYNTHETIC_FAMILIES

    return "mixed" if name == "synthetic-mixed" else (SYNTHETIC_FAMILIES.get(name) if root is None else None)


def build_training_data(cfg: TrainConfig):
    """The mixed training set of ``cfg.datasets`` with BANet-2D augmentation; the generator's
    families take ``--seed``, ``--synthetic-size`` and the fractions."""
    from .data import Augmentor, SyntheticStereo, TrainingSet, build_dataset

    parts = []
    for name, root in dataset_roots(cfg):
        if family := synthetic_family(name, root):
            h, w = cfg.synthetic_size
            base = SyntheticStereo(family=family, split="train", seed=cfg.seed, size=(h, w), length=10_000_000,
                                   photo_fraction=cfg.photo_fraction,
                                   large_disparity_fraction=cfg.large_disparity_fraction,
                                   floor_fraction=cfg.floor_fraction,
                                   max_disparity=float(min(cfg.max_disparity, int(0.75 * w))))
            base.preload()  # before DataLoader workers fork, so they share the segmented photos
        else:
            base = build_dataset(name, root=root, split=cfg.train_split)
        parts.append(base)
    # One augmenting view over the concatenation: each pair has its own index, so no two draw the same crop.
    return TrainingSet(parts[0] if len(parts) == 1 else ConcatDataset(parts),
                       Augmentor(crop=tuple(cfg.crop), jpeg_prob=cfg.jpeg_prob), seed=cfg.seed)


def training_sampler(cfg: TrainConfig, dataset, world: int, rank: int, start_step: int, end_step: int) -> "StepSampler":
    """The `StepSampler` a run of ``cfg`` draws ``dataset`` (`build_training_data`'s) with: its seed,
    per-rank batch and dataset weights over the parts of the concatenation."""
    parts = dataset.base.datasets if isinstance(dataset.base, ConcatDataset) else [dataset.base]
    return StepSampler(len(dataset), cfg.batch_size // world, world, rank, cfg.seed, start_step, end_step,
                       part_lengths=[len(d) for d in parts], weights=cfg.dataset_weights)


def build_validation_data(cfg: TrainConfig) -> dict:
    """Small fixed validation sets: one per synthetic family, from seeds and photos never used in
    training, and, for each benchmark trained on, ``val_samples`` pairs evenly spread over its
    held-out "val" split (none with ``train_split: all``, which trains on those)."""
    from torch.utils.data import Subset

    from .data import SyntheticStereo, build_dataset

    h, w = cfg.val_size
    sets = {
        fam: SyntheticStereo(family=fam, split="val", seed=10_000 + cfg.seed, size=(h, w), length=cfg.val_samples,
                             max_disparity=float(min(cfg.max_disparity, int(0.75 * w))))
        for fam in ("layered", "photo")
    }
    if cfg.train_split != "all":
        for name, root in dataset_roots(cfg):
            if not synthetic_family(name, root):  # the generator's families have theirs above
                ds = build_dataset(name, root=root, split="val")
                n = min(cfg.val_samples, len(ds))
                sets[name] = Subset(ds, np.linspace(0, len(ds) - 1, n).round().astype(int).tolist())
    return sets


def validate(model: torch.nn.Module, val_sets: dict, max_disparity: int) -> dict:
    """EPE / Bad-3 per validation family (and the held-out real scene when available)."""
    from .inference import StereoEstimator
    from .metrics import aggregate, disparity_metrics

    was_training = model.training
    # retain_memory=False: training leaves malloc alone (mafnet_ros.memory), validation too
    est = StereoEstimator(unwrap(model), device=str(next(model.parameters()).device), retain_memory=False)
    results = {}
    sets = dict(val_sets)
    try:
        from .data import load_real_scene

        sets["real"] = [load_real_scene()]
    except (ImportError, FileNotFoundError):
        pass
    for name, ds in sets.items():
        rows = []
        for i in range(len(ds)):
            s = ds[i]
            pred = est.predict(s["left"], s["right"])
            rows.append(disparity_metrics(pred, s["disparity"], s["valid"], max_disparity=max_disparity))
        agg = aggregate(rows)
        results[name] = {k: float(agg[k]) for k in ("epe", "bad2", "bad3") if k in agg}
    model.train(was_training)
    return results


def set_seed(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def rng_state() -> dict:
    """RNG states as plain data (tensors, ints, tuples) so checkpoints load with weights_only=True."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "numpy": (kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, gauss),
             "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():  # as many devices as both machines have
        for i, s in enumerate(state["cuda"][:torch.cuda.device_count()]):
            torch.cuda.set_rng_state(s, i)


def init_distributed(device: str = "auto") -> tuple[int, int, int]:
    """(rank, world, local_rank) from torchrun's environment; initialises the process group (NCCL on
    the GPUs, one per local rank; gloo where there are none or ``device`` is cpu)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, 0
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    backend = "nccl" if torch.cuda.is_available() and device != "cpu" else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(local_rank)
    dist.init_process_group(backend=backend)
    return rank, world, local_rank


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig):
    """AdamW and a one-cycle schedule (Sec. 3.1): linear warm-up over warmup_fraction of the steps to
    ``lr``, then linear decay to lr / 2.5e5 (OneCycleLR's div_factor 25 x final_div_factor 1e4),
    reached as the last step ends (``total_steps`` = steps + 1: the schedule's points are the lr
    before each step and after the last).

    Until 2026-12-21 the schedule was built for steps + 100 (RAFT-Stereo's code does so), so a run
    ended at 100 / (steps + 100) of its peak: 1.4 % after 7000 steps, 7.8 % after 1200. Runs
    started before keep that length when they resume (the scheduler's saved state holds it)."""
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=cfg.lr, total_steps=cfg.steps + 1, pct_start=cfg.warmup_fraction,
        anneal_strategy="linear", cycle_momentum=False,
    )
    return opt, sched


# TrainConfig keys a resumed run may change: where and how often it reports, and on what it runs.
# Every other key shapes the trajectory (the schedule's length and peak, the data, the loss, the
# starting weights: another --init with an --out that holds a run means a new run), which an
# exact resume keeps: a changed one is refused (OneCycleLR would keep its saved length and peak anyway,
# and raise once a longer run passes the old end).
RESUME_MAY_CHANGE = frozenset({"out", "root", "workers", "device", "num_threads", "log_every", "val_every",
                               "val_samples", "val_size", "ckpt_every", "keep_every"})

# Consecutive steps with a non-finite gradient after which the run stops (one is skipped, not applied).
MAX_NONFINITE_STEPS = 20


def _worker_ignores_stop_signals(worker_id: int) -> None:
    """DataLoader workers leave Ctrl-C and SIGTERM to the main process: `timeout`, systemd and Slurm
    signal the whole process group, and a worker killed by it crashed the run before its checkpoint
    (the main process stops the workers itself once it has saved)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


class StopRequest:
    """SIGINT (Ctrl-C) and SIGTERM (a scheduler's preemption, a session's end) ask the loop to stop
    after the step in progress, with a checkpoint: the run resumes from that step, not from the last
    periodic checkpoint. A second signal of the same kind acts at once (its previous handler is back
    after the first). A signal mid-step never lands in a half-applied optimizer step, as raising
    KeyboardInterrupt would. A signal the process was started to ignore (a background job's SIGINT)
    stays ignored.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict = {}

    def _handle(self, signum, frame) -> None:
        self.signum = signum
        signal.signal(signum, self._previous.get(signum, signal.SIG_DFL))

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():  # signals reach the main thread only
            for s in self.SIGNALS:
                if signal.getsignal(s) is not signal.SIG_IGN:
                    # None: a handler not set from Python; the default stands in for it afterwards
                    self._previous[s] = signal.signal(s, self._handle) or signal.SIG_DFL
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)


def check_resume_config(saved: dict, cfg: TrainConfig, path: Path) -> None:
    """Refuse to resume ``path`` (saved ``train_config``) under a config that changes the trajectory."""
    now = json.loads(json.dumps(dataclasses.asdict(cfg)))  # as plain data: a tuple equals its list
    # A key the run's config lacks was added later: that run trained with its default.
    saved = {**json.loads(json.dumps(dataclasses.asdict(TrainConfig()))), **json.loads(json.dumps(saved))}
    changed = {k: (saved[k], now[k]) for k in saved.keys() & now.keys() - RESUME_MAY_CHANGE if saved[k] != now[k]}
    if changed:
        what = ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in sorted(changed.items()))
        raise SystemExit(f"mafnet train: {path} was trained with other settings ({what}); resuming continues "
                         f"that run exactly, so pass its settings again, or start a new run from its weights "
                         f"with --init {path} --out NEW_DIR")


def check_resume_data(payload: dict, cfg: TrainConfig, path: Path) -> None:
    """Refuse to resume a run on synthetic data that this code renders differently (another
    `synthetic.DATA_VERSION`: its seed would draw other scenes from there on). Checkpoints from
    before the version was saved hold version 1."""
    if not any(name.startswith("synthetic") for name in cfg.datasets):
        return
    saved = int(payload.get("data_version", 1))
    if saved != DATA_VERSION:
        raise SystemExit(f"mafnet train: {path} was trained on synthetic data version {saved}; this code renders "
                         f"version {DATA_VERSION} (mafnet_ros/data/synthetic.py, DATA_VERSION), so resuming would "
                         f"change its scenes mid-run: finish it with the code it started with (git SHA in "
                         f"{path.parent / 'config.yaml'}), or start a new run from its weights with --init {path} --out NEW_DIR")


def forget_validation_after(path: Path, step: int) -> None:
    """Drop ``val.jsonl`` lines of steps after ``step``: a run stopped between validating and
    saving validates those steps again when it resumes, and each step keeps one line. A line cut
    short (the process killed mid-append) is dropped too: it would block every resume."""
    if not path.is_file():
        return

    def step_of(line: str) -> float:
        try:
            return json.loads(line).get("step", 0)
        except (json.JSONDecodeError, AttributeError):
            return math.inf
    lines = path.read_text().splitlines()
    kept = [line for line in lines if line.strip() and step_of(line) <= step]
    if len(kept) != len(lines):
        path.write_text("".join(line + "\n" for line in kept))


def bn_statistics_warning(cfg: TrainConfig, device_type: str, world: int) -> str:
    """What rank 0 says when BatchNorm is not synchronised: under DDP each rank normalises with its own
    batch's statistics (PyTorch's default), and SyncBatchNorm needs CUDA (NCCL)."""
    if cfg.sync_bn and device_type != "cuda":
        return (f"mafnet train: --sync-bn is CUDA-only (SyncBatchNorm needs NCCL); on {device_type} BatchNorm "
                f"statistics stay per rank")
    if cfg.sync_bn:
        return "mafnet train: --sync-bn does nothing in one process (its BatchNorm already sees the whole batch)"
    return (f"mafnet train: BatchNorm statistics are per rank ({cfg.batch_size // world} of the global batch "
            f"{cfg.batch_size} each){'; --sync-bn shares them' if device_type == 'cuda' else ''}")


def train(cfg: TrainConfig, progress: bool = True, stop_after: int | None = None) -> dict:
    """Run (or resume) training; returns a summary dict. Checkpoints go to ``cfg.out/last.pt``.

    ``stop_after``: leave (with a checkpoint) once this step is reached, keeping the schedule of
    ``cfg.steps``: for time-boxed sessions that resume later.
    """
    rank, world, local_rank = init_distributed(cfg.device)
    if cfg.batch_size % world:
        raise SystemExit(f"batch size {cfg.batch_size} is not divisible by the {world} processes")
    from .inference import resolve_device

    gpu_ranks = world > 1 and torch.cuda.is_available() and cfg.device != "cpu"
    device = torch.device(f"cuda:{local_rank}") if gpu_ranks else resolve_device(cfg.device)
    if device.type == "cuda":  # fixed crop size: cuDNN's autotuner pays once. Set here, on every rank:
        torch.backends.cudnn.benchmark = True  # validation's StereoEstimator would switch it on mid-run, rank 0 only
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    out = Path(cfg.out)
    last = out / "last.pt"
    set_seed(cfg.seed)
    # channels-last (NHWC) weights and inputs: oneDNN's and cuDNN's preferred layout; measured on
    # the 2-core Xeon, batch 4 at 128x256 with bf16: 0.61 vs 0.66 s per step
    model = MAFNet(MAFNetConfig(variant=cfg.variant, max_disparity=cfg.max_disparity)).to(
        device, memory_format=torch.channels_last)
    opt, sched = make_optimizer(model, cfg)
    step = 0
    resumed_meta: dict = {}  # the checkpoint's metadata when resuming: wall time and validation so far
    scaler_state = None
    if last.is_file():
        payload = read_checkpoint(last)
        check_resume_data(payload, cfg, last)  # first: another data version cannot resume with any settings
        check_resume_config(payload.get("train_config", {}), cfg, last)
        resumed_meta = payload.get("metadata", {})
        model.load_state_dict(strip_wrapper_prefixes(payload["state_dict"]))
        opt.load_state_dict(payload["optimizer"])
        sched.load_state_dict(payload["scheduler"])
        step = int(payload["step"])
        scaler_state = payload.get("scaler")  # CUDA fp16 runs: the loss scale reached
        set_rng_state(payload["rng"])
        if rank == 0:
            print(f"resuming {last} at step {step}", file=sys.stderr)
            forget_validation_after(out / "val.jsonl", step)
    elif cfg.init:
        payload = read_checkpoint(cfg.init)
        try:
            model.load_state_dict({k: v.float() if v.is_floating_point() else v
                                   for k, v in strip_wrapper_prefixes(payload["state_dict"]).items()})
        except RuntimeError as err:  # another variant or max disparity: torch lists every tensor
            saved = payload.get("config", {})
            raise ValueError(f"--init {cfg.init} holds a {saved.get('variant', '?')} network (max disparity "
                             f"{saved.get('max_disparity', '?')}), not --variant {cfg.variant} with max disparity "
                             f"{cfg.max_disparity}: {str(err).splitlines()[0]}") from None
        if rank == 0:
            print(f"initialised from {cfg.init}", file=sys.stderr)
    if step == 0 and rank == 0:  # a start (again) in a folder whose earlier run never checkpointed:
        forget_validation_after(out / "val.jsonl", 0)  # its validation lines are of weights that are gone
    if world > 1:  # every rank resumes from the same step: one run directory, shared by the nodes
        steps = [None] * world
        dist.all_gather_object(steps, step)
        if len(set(steps)) > 1:
            raise SystemExit(f"mafnet train: the ranks found different checkpoints in {out} (steps {steps}): "
                             f"give every node the same --out on a shared filesystem")
    if cfg.sync_bn and device.type == "cuda" and world > 1:
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    elif rank == 0 and (world > 1 or cfg.sync_bn):
        print(bn_statistics_warning(cfg, device.type, world), file=sys.stderr)
    ddp_model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[local_rank] if device.type == "cuda" else None) if world > 1 else model
    summary = {"step": step, "world": world}
    if step >= cfg.steps:
        return summary

    dataset = build_training_data(cfg)
    end = min(cfg.steps, stop_after) if stop_after else cfg.steps
    sampler = training_sampler(cfg, dataset, world, rank, step, end)
    loader = DataLoader(dataset, batch_sampler=sampler, num_workers=cfg.workers, pin_memory=device.type == "cuda",
                        worker_init_fn=_worker_ignores_stop_signals,
                        persistent_workers=False, prefetch_factor=4 if cfg.workers else None)
    writer = None
    code_sha = git_sha()  # the code this process runs: HEAD may move while it trains
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        resolved = dataclasses.asdict(cfg) | {"git_sha": code_sha, "world_size": world}
        (out / "config.yaml").write_text(yaml.safe_dump(resolved, sort_keys=False))
        try:
            from torch.utils.tensorboard import SummaryWriter

            # purge_step: a resumed run drops the events logged after its checkpoint (steps > step), as val.jsonl
            # does; a run started again in a folder whose first run never checkpointed drops all of them
            writer = SummaryWriter(str(out / "tb"), purge_step=step + 1 if step or (out / "tb").is_dir() else None)
        except ImportError:
            print("mafnet train: TensorBoard is not installed, so no TensorBoard scalars are written "
                  "(the log and val.jsonl still are); pip install 'mafnet_ros[train]' adds it",
                  file=sys.stderr)
            writer = None
    val_sets = build_validation_data(cfg) if rank == 0 and cfg.val_every else {}
    use_amp = cfg.amp and device.type == "cuda"
    use_bf16 = cfg.cpu_bf16 and device.type == "cpu"
    if use_bf16 and not cpu_has_bf16():
        raise SystemExit("--cpu-bf16: this CPU has no bf16 support in oneDNN (AMX or AVX512-BF16)")
    cuda_bf16 = use_amp and cfg.cuda_amp_dtype == "bf16"
    if cuda_bf16 and not torch.cuda.is_bf16_supported():
        raise SystemExit("--cuda-amp-dtype bf16: this GPU has no bf16 (it needs compute capability 8.0, Ampere, or newer)")
    amp_dtype = torch.bfloat16 if use_bf16 or cuda_bf16 else torch.float16
    # The loss scaler guards fp16's narrow exponent range; bf16 has fp32's, so it runs without one.
    use_scaler = use_amp and amp_dtype == torch.float16
    scaler = torch.amp.GradScaler("cuda", enabled=use_scaler)
    if use_scaler and scaler_state:
        scaler.load_state_dict(scaler_state)
    ddp_model.train()
    bar = None
    if rank == 0 and progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc="train", dynamic_ncols=True, mininterval=5)
    t_last, n_last = time.time(), step
    losses = []

    def save(path: Path) -> None:
        meta = {"training_data": cfg.datasets, "train_split": cfg.train_split, "steps": step, "variant": cfg.variant, "git_sha": code_sha,
                "wall_time_s": summary.get("wall_time_s", 0.0)}
        if last_validation:
            meta["validation"] = last_validation  # the latest val.jsonl line (its own "step")
        save_checkpoint(model, path, metadata=meta, optimizer=opt.state_dict(), scheduler=sched.state_dict(),
                        step=step, rng=rng_state(), train_config=dataclasses.asdict(cfg), data_version=DATA_VERSION,
                        **({"scaler": scaler.state_dict()} if use_scaler else {}))

    start_wall = time.time()
    prev_wall = float(resumed_meta.get("wall_time_s", 0.0))
    last_validation = dict(resumed_meta.get("validation", {}))
    nonfinite_run = 0
    with StopRequest() as stop_request:
        for batch in loader:
            left = batch["left"].to(device, non_blocking=True).contiguous(memory_format=torch.channels_last)
            right = batch["right"].to(device, non_blocking=True).contiguous(memory_format=torch.channels_last)
            gt = batch["disparity"].to(device, non_blocking=True)
            valid = batch["valid"].to(device, non_blocking=True)
            buffers = [b.clone() for b in model.buffers()]  # BatchNorm's running stats, restored if this step is skipped
            with torch.autocast(device.type, dtype=amp_dtype, enabled=use_amp or use_bf16):
                out_ = ddp_model(left, right)
            pixel_counts = None
            if world > 1:  # each term the mean over the global batch's valid pixels (sparse KITTI GT: the
                # ranks' counts differ), not each rank's own mean; DDP then averages the gradients
                pixel_counts = loss_pixel_counts(gt, valid, cfg.max_disparity)
                dist.all_reduce(pixel_counts, op=dist.ReduceOp.SUM)
                pixel_counts = pixel_counts / world
            loss, terms = mafnet_loss(out_, gt, valid, cfg.max_disparity, cfg.lambda0, cfg.lambda1,
                                      pixel_counts=pixel_counts, unimodal_weight=cfg.unimodal_weight)
            opt.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.unscale_(opt)
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            # A non-finite gradient (NaN/inf loss) is skipped, not applied: clipping would scale every
            # gradient by NaN, and the next checkpoint would overwrite last.pt with NaN weights. With fp16
            # the scaler skips it itself (and lowers the scale). The norm is the all-reduced one under DDP,
            # so every rank decides alike.
            if use_scaler or torch.isfinite(grad_norm):
                scaler.step(opt)
            if torch.isfinite(grad_norm):
                nonfinite_run = 0
            else:
                nonfinite_run += 1
                summary["skipped_steps"] = summary.get("skipped_steps", 0) + 1
                with torch.no_grad():  # a NaN forward reached the running stats too
                    for b, kept in zip(model.buffers(), buffers):
                        b.copy_(kept)
                if rank == 0 and not (use_scaler and nonfinite_run == 1):  # fp16: the scaler calibrating
                    print(f"step {step + 1}: non-finite gradient (loss {float(loss.detach()):.3g}), step skipped"
                          + (f" (loss scale {scaler.get_scale():g})" if use_scaler else ""), file=sys.stderr)
                if nonfinite_run >= MAX_NONFINITE_STEPS:
                    raise SystemExit(f"mafnet train: {nonfinite_run} steps in a row with a non-finite gradient: the "
                                     f"run diverged; {last} holds the last finite weights (lower --lr?)")
            scaler.update()
            if nonfinite_run:  # this step was skipped: torch's "scheduler before optimizer" warning is
                # about a misordered loop, not this (the schedule advances as if it stepped)
                with warnings.catch_warnings():
                    warnings.filterwarnings("ignore", message="Detected call of `lr_scheduler.step")
                    sched.step()
            else:
                sched.step()
            step += 1
            step_loss, stop = terms["loss"], stop_request.signum is not None
            if world > 1:  # one all-reduce: the global batch's loss and its terms (each rank's is its
                # pixels' sum over the global count / world, so the mean over ranks is the global mean), and
                # whether any rank got a stop signal (each gets it, maybe a step apart): all stop at one step
                names = [k for k in terms if k != "loss"]
                both = torch.stack([step_loss.detach().float(), *(terms[k].float() for k in names),
                                    torch.tensor(float(stop), device=step_loss.device)])
                dist.all_reduce(both, op=dist.ReduceOp.SUM)
                step_loss, stop = both[0] / world, bool(both[-1] > 0)
                terms = {**terms, **{k: both[1 + i] / world for i, k in enumerate(names)}}
            losses.append(float(step_loss))
            summary["wall_time_s"] = prev_wall + time.time() - start_wall
            if rank == 0:
                if bar is not None:
                    bar.update(1)
                if step % cfg.log_every == 0:
                    now = time.time()
                    speed = (step - n_last) / max(now - t_last, 1e-9)
                    t_last, n_last = now, step
                    mean_loss = float(np.mean(losses[-cfg.log_every:]))
                    if bar is not None:
                        bar.set_postfix(loss=f"{mean_loss:.3f}", it_s=f"{speed:.2f}", lr=f"{sched.get_last_lr()[0]:.1e}")
                    else:  # --no-progress (logs, nohup): one plain line per log_every steps
                        print(f"step {step}/{cfg.steps} loss {mean_loss:.3f} {speed:.2f} it/s lr {sched.get_last_lr()[0]:.1e}",
                              flush=True)
                    if writer:
                        writer.add_scalar("train/loss", mean_loss, step)
                        writer.add_scalar("train/loss_d0", float(terms["loss_d0"]), step)
                        writer.add_scalar("train/loss_d1", float(terms["loss_d1"]), step)
                        if "loss_unimodal" in terms:
                            writer.add_scalar("train/loss_unimodal", float(terms["loss_unimodal"]), step)
                        writer.add_scalar("train/lr", sched.get_last_lr()[0], step)
                        writer.add_scalar("train/grad_norm", float(grad_norm), step)
                        writer.add_scalar("train/steps_per_s", speed, step)
                # validation first: the checkpoint of this step carries its numbers
                if cfg.val_every and (step % cfg.val_every == 0 or step == cfg.steps):
                    res = validate(model, val_sets, cfg.max_disparity)
                    line = {"step": step, **{f"{k}/{m}": v for k, r in res.items() for m, v in r.items()}}
                    last_validation = line
                    with open(out / "val.jsonl", "a") as fh:
                        fh.write(json.dumps(line) + "\n")
                    if writer:
                        for k, v in line.items():
                            if k != "step":
                                writer.add_scalar(f"val/{k}", v, step)
                    msg = f"step {step}: " + ", ".join(f"{k} {v:.3f}" for k, v in line.items() if k != "step")
                    if bar is not None:
                        bar.write(msg)
                    else:
                        print(msg, flush=True)
                if step % cfg.ckpt_every == 0 or step == end:
                    save(last)
                if cfg.keep_every and step % cfg.keep_every == 0:
                    save(out / f"step_{step:07d}.pt")
            if stop:
                if rank == 0:
                    if not (step % cfg.ckpt_every == 0 or step == end):
                        save(last)
                    print(f"stopped by a signal after step {step}: {last} holds it; run the same command "
                          f"again to resume", file=sys.stderr, flush=True)
                summary["stopped_by_signal"] = stop_request.signum or signal.SIGTERM  # (another rank's)
                break
    if bar is not None:
        bar.close()
    if writer:
        writer.close()
    summary.update(step=step, final_loss=float(np.mean(losses[-10:])) if losses else math.nan, losses=losses)
    if world > 1:
        # Sanity check of data parallelism: every rank must hold the same weights.
        flat = torch.cat([p.detach().float().flatten() for p in model.parameters()])
        gathered = [torch.empty_like(flat) for _ in range(world)]
        dist.all_gather(gathered, flat)
        summary["rank_weight_max_abs_diff"] = max(float((g - flat).abs().max()) for g in gathered)
        dist.destroy_process_group()
    return summary


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mafnet train", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Errors in the files, data or device print one line (exit 2); with "
                                       "MAFNET_TRACEBACK=1 they are raised with their traceback (exit 1).")
    p.add_argument("--preset", choices=sorted(PRESETS))
    p.add_argument("--config", help="YAML file of TrainConfig keys (applied after the preset)")
    p.add_argument("--out", help="run directory (checkpoints, config.yaml, TensorBoard); resumes if it holds last.pt")
    p.add_argument("--variant", choices=["baseline", "affa", "mafnet"])
    p.add_argument("--max-disparity", dest="max_disparity", type=int)
    p.add_argument("--datasets", type=lambda s: s.split(","), help="comma list: synthetic-mixed, sceneflow, kitti2012, ...")
    p.add_argument("--root", help="dataset root, or one per dataset, comma-separated (kitti2012,kitti2015)")
    p.add_argument("--dataset-weights", dest="dataset_weights", type=lambda s: [float(x) for x in s.split(",")],
                   help="comma list, one per dataset: how often each is drawn (default: every pair equally often)")
    p.add_argument("--train-split", dest="train_split", help="dataset split to train on (train, all)")
    p.add_argument("--steps", type=int)
    p.add_argument("--batch-size", dest="batch_size", type=int, help="global batch over all processes")
    p.add_argument("--crop", action=SizeAction, help="training crop, HxW or H W")
    p.add_argument("--synthetic-size", dest="synthetic_size", action=SizeAction,
                   help="generated scene size, HxW or H W")
    p.add_argument("--photo-fraction", dest="photo_fraction", type=float)
    p.add_argument("--large-disparity-fraction", dest="large_disparity_fraction", type=float,
                   help="share of synthetic training scenes whose disparities reach past max-disparity/2 (default 0)")
    p.add_argument("--floor-fraction", dest="floor_fraction", type=float,
                   help="share of synthetic training scenes given a weakly textured ground plane across the left "
                        "border (default 0)")
    p.add_argument("--jpeg-prob", dest="jpeg_prob", type=float,
                   help="share of training pairs JPEG-compressed at quality 70-95 (compressed image topics)")
    p.add_argument("--unimodal-weight", dest="unimodal_weight", type=float,
                   help="weight of a two-hot cross-entropy on the candidates' probability beside Eq. (3) "
                        "(default 0: the paper's loss alone)")
    p.add_argument("--lr", type=float)
    p.add_argument("--weight-decay", dest="weight_decay", type=float)
    p.add_argument("--warmup-fraction", dest="warmup_fraction", type=float)
    p.add_argument("--grad-clip", dest="grad_clip", type=float)
    p.add_argument("--seed", type=int)
    p.add_argument("--init", help="start from this checkpoint's weights (fine-tuning)")
    p.add_argument("--workers", type=int)
    p.add_argument("--device")
    p.add_argument("--no-amp", dest="amp", action="store_const", const=False)
    p.add_argument("--cuda-amp-dtype", dest="cuda_amp_dtype", choices=["fp16", "bf16"],
                   help="autocast dtype on CUDA (default fp16 with a loss scaler; bf16 on Ampere and newer)")
    p.add_argument("--cpu-bf16", dest="cpu_bf16", action="store_const", const=True,
                   help="bf16 autocast on CPU (1.4x faster steps on an AMX Xeon; the loss stays fp32)")
    p.add_argument("--sync-bn", dest="sync_bn", action="store_const", const=True)
    p.add_argument("--num-threads", dest="num_threads", type=int)
    p.add_argument("--log-every", dest="log_every", type=int)
    p.add_argument("--val-every", dest="val_every", type=int)
    p.add_argument("--val-samples", dest="val_samples", type=int)
    p.add_argument("--ckpt-every", dest="ckpt_every", type=int)
    p.add_argument("--keep-every", dest="keep_every", type=int)
    p.add_argument("--stop-after", type=int, help="stop (with a checkpoint) at this step; resume later with the same command")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    from .checkpoint import CheckpointError

    args = build_parser().parse_args(argv)
    if args.stop_after is not None and args.stop_after < 1:
        print(f"mafnet train: --stop-after {args.stop_after} must be >= 1", file=sys.stderr)
        return 2
    try:
        cfg = resolve_config(args)
        summary = train(cfg, progress=not args.no_progress, stop_after=args.stop_after)
    except (CheckpointError, FileNotFoundError, ValueError, OSError, yaml.YAMLError) as err:
        # user errors (a missing --root or --init, an unknown dataset, no GPU, an unwritable --out): one line;
        # a ValueError can also be a fault of ours deep in a step, hence the opt-in traceback
        if os.environ.get("MAFNET_TRACEBACK", "0") not in ("", "0"):
            raise
        print(f"mafnet train: {err}", file=sys.stderr)
        return 2
    except SystemExit as stop:  # refusals that say why (bad settings, a changed resume): the same exit code
        if not isinstance(stop.code, str):
            raise
        print(stop.code, file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        # One line of JSON; the per-step losses are in TensorBoard, only the first ten are printed.
        printed = {k: v for k, v in summary.items() if k != "losses"}
        printed["first_losses"] = summary.get("losses", [])[:10]
        print(json.dumps(printed))
    return 128 + int(summary["stopped_by_signal"]) if "stopped_by_signal" in summary else 0  # as the shell says


if __name__ == "__main__":
    sys.exit(main())
