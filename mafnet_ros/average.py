"""`mafnet average CKPT CKPT ... --out FILE`: one network from the weights of several.

A uniform average of checkpoints of the same architecture along one training trajectory (the
stages of a run, or a run's last few ``step_*.pt``): stochastic weight averaging (Izmailov et al.,
"Averaging Weights Leads to Wider Optima and Better Generalization", UAI 2018) and, for runs
fine-tuned from one network, a "model soup" (Wortsman et al., ICML 2022). Not in the MAFNet paper;
it changes no layer, only which weights the network holds. How v1.6 of the shipped weights was
made: mafnet_ros/weights/HISTORY.md.

The BatchNorm running statistics of an average are not the statistics of the averaged network.
``--bn-batches N`` re-estimates them as SWA does (its ``update_bn``): reset, then a cumulative
average over N training batches, forward passes only, drawn as the first checkpoint's training run
drew its first N (its ``train_config``: datasets and their weights, crop, batch size, augmentation;
`mafnet_ros.train.StepSampler`) under a seed of your own.
Without it the running statistics are averaged like the weights.
"""
from __future__ import annotations

import argparse
import hashlib
import sys
import time
from pathlib import Path

import torch

from .checkpoint import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint, unwrap


def average_weights(models: list[torch.nn.Module]) -> dict:
    """The uniform mean of ``models``' floating-point state (weights and BatchNorm running stats);
    integer buffers (BatchNorm's ``num_batches_tracked``) are taken from the first."""
    states = [unwrap(m).state_dict() for m in models]
    return {k: torch.stack([s[k].float() for s in states]).mean(0) if v.is_floating_point() else v.clone()
            for k, v in states[0].items()}


def average_checkpoints(paths: list) -> tuple[torch.nn.Module, list[dict]]:
    """Load ``paths`` (the same model config each) and return (the averaged MAFNet, their metadata).
    Raises CheckpointError for an unreadable file or a config that differs from the first's."""
    if not paths:
        raise ValueError("average needs at least one checkpoint")
    loaded = [load_checkpoint(p) for p in paths]
    first = loaded[0][0].config.to_dict()
    for path, (model, _) in zip(paths[1:], loaded[1:]):
        cfg = model.config.to_dict()
        if cfg != first:
            diff = ", ".join(f"{k} {first.get(k)!r} vs {cfg.get(k)!r}" for k in sorted(first.keys() | cfg.keys())
                             if first.get(k) != cfg.get(k))
            raise CheckpointError(f"{path} is another network than {paths[0]} ({diff}): only checkpoints of one "
                                  f"architecture can be averaged")
    model = loaded[0][0]
    model.load_state_dict(average_weights([m for m, _ in loaded]))
    return model, [meta for _, meta in loaded]


@torch.no_grad()
def reestimate_batchnorm(model: torch.nn.Module, dataset, batches) -> torch.nn.Module:
    """Replace every BatchNorm's running mean and variance by their cumulative average over
    ``batches`` (lists of keys of ``dataset``, whose items are dicts with "left" and "right" CHW
    tensors), the network in training mode without gradients; returns it in eval mode with its
    momenta restored. Only the running statistics change."""
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    momenta = [bn.momentum for bn in bns]
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative moving average: each batch counts equally
    model.train()
    for keys in batches:
        items = [dataset[k] for k in keys]
        model(torch.stack([s["left"] for s in items]), torch.stack([s["right"] for s in items]))
    for bn, momentum in zip(bns, momenta):
        bn.momentum = momentum
    return model.eval()


def batchnorm_data(train_config: dict, seed: int, root: str | None, batches: int):
    """The training data a run's ``train_config`` describes and the keys of its first ``batches``
    batches as that run's sampler draws them, under ``seed`` instead of the run's (on synthetic
    data, a seed no run used draws scenes none saw): (dataset, list of key lists)."""
    from .train import build_training_data, config_from_saved, training_sampler

    cfg = config_from_saved(train_config)
    cfg.seed = seed
    if root is not None:
        cfg.root = root
    data = build_training_data(cfg)
    return data, list(training_sampler(cfg, data, 1, 0, 0, batches))


def describe(path) -> dict:
    """What the output's metadata says of one input: its path and sha256, and its version (a shipped
    file) or its run, seed, step and wall time (a training checkpoint)."""
    payload = read_checkpoint(path)
    meta, train = payload.get("metadata", {}), payload.get("train_config")
    entry = {"path": str(path), "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest()}
    if meta.get("version"):
        entry["version"] = meta["version"]
    if "step" in payload and isinstance(train, dict):
        entry.update(run=train.get("out"), seed=train.get("seed"), step=payload["step"],
                     wall_time_s=meta.get("wall_time_s"))
    return entry


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mafnet average", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    p.add_argument("checkpoints", nargs="+", metavar="CKPT",
                   help="checkpoints of one architecture (last.pt, step_*.pt, shipped files); the first one's "
                        "train_config gives --bn-batches its data")
    p.add_argument("--out", required=True, help="the averaged checkpoint to write")
    p.add_argument("--bn-batches", type=int, default=0,
                   help="re-estimate BatchNorm statistics on this many training batches (0: average them)")
    p.add_argument("--bn-seed", type=int, default=None,
                   help="seed of those batches (required with --bn-batches; use one the runs did not train on)")
    p.add_argument("--root", default=None, help="dataset root(s) for those batches, if moved since training")
    p.add_argument("--full-precision", action="store_true", help="store float32 (default: fp16, as shipped)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.bn_batches < 0:
        print("mafnet average: --bn-batches must be >= 0", file=sys.stderr)
        return 2
    if args.bn_batches and args.bn_seed is None:
        print("mafnet average: --bn-batches needs --bn-seed (a seed the averaged runs did not train on)", file=sys.stderr)
        return 2
    try:
        model, metas = average_checkpoints(args.checkpoints)
    except CheckpointError as e:
        print(f"mafnet average: {e}", file=sys.stderr)
        return 2
    bn = "averaged"
    if args.bn_batches:
        train_config = metas[0].get("train_config")
        if not isinstance(train_config, dict) or not train_config.get("datasets"):
            print(f"mafnet average: {args.checkpoints[0]} does not say what it was trained on (no train_config), "
                  f"so --bn-batches has no data to draw: put first one that does (`mafnet train`'s, or the shipped weights)", file=sys.stderr)
            return 2
        t0 = time.perf_counter()
        try:
            data, batches = batchnorm_data(train_config, args.bn_seed, args.root, args.bn_batches)
            reestimate_batchnorm(model, data, batches)
        except (FileNotFoundError, ValueError, KeyError, OSError, SystemExit) as e:
            print(f"mafnet average: cannot draw the training data of {args.checkpoints[0]} "
                  f"({', '.join(train_config['datasets'])}; --root to point at a moved dataset): {e}", file=sys.stderr)
            return 2
        bn = (f"re-estimated on {args.bn_batches} batches of {len(batches[0])} ({', '.join(train_config['datasets'])}, "
              f"seed {args.bn_seed}) in {time.perf_counter() - t0:.0f} s")
    sources = [describe(p) for p in args.checkpoints]
    seen: dict[str, str] = {}
    for entry in sources:  # the same weights twice (last.pt and the step_*.pt of its step): they weigh double
        if entry["sha256"] in seen:
            print(f"warning: {entry['path']} holds the same file as {seen[entry['sha256']]}: its weights count "
                  f"twice in the average", file=sys.stderr)
        seen.setdefault(entry["sha256"], entry["path"])
    metadata = {"averaged_from": sources,
                "batchnorm_statistics": bn, "bn_seed": args.bn_seed if args.bn_batches else None,
                "note": f"uniform average of {len(args.checkpoints)} checkpoints (mafnet average)"}
    if isinstance(metas[0].get("train_config"), dict):
        metadata["train_config"] = metas[0]["train_config"]
    try:
        out = save_checkpoint(model, args.out, metadata=metadata, half=not args.full_precision)
    except OSError as e:
        print(f"mafnet average: {e}", file=sys.stderr)
        return 2
    print(f"averaged {len(args.checkpoints)} checkpoints, BatchNorm statistics {bn}: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
