"""`mafnet eval`: benchmark evaluation of MAFNet and the OpenCV baselines on the same images.

    mafnet eval --dataset NAME [--root DIR] [--checkpoint F] [--split S] [--limit N]
                [--baselines sgbm,bm|none] [--out DIR] [--device D]

Every method sees the same pairs in the same run; every number comes from
:func:`mafnet_ros.metrics.disparity_metrics`, combined with :func:`mafnet_ros.metrics.aggregate`
under the benchmark's own rule (pooled or per-image, :data:`~mafnet_ros.metrics.BENCHMARK_AGGREGATION`).
The table follows the paper's Tables I-III (the columns each benchmark uses) plus runtime; the
results go to ``OUT/results.json`` (per image and summary) and ``OUT/results.md``, with a colour
preview of the first pair in ``OUT/preview.png``.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cli import SizeAction
from .metrics import BENCHMARK_AGGREGATION, aggregate, disparity_metrics, latency_stats, middlebury_weight

SYNTHETIC = ("synthetic-layered", "synthetic-photo")
REAL_SCENE = "real-motorcycle"
_TIME = ("Time (ms)", "ms")


@dataclass(frozen=True)
class Benchmark:
    """What one dataset is scored on: table columns (header, metric key), GT range, default split.

    Default splits: Scene Flow TEST; KITTI "val" (every 5th training pair, the one the
    ``kitti-finetune`` preset holds out; a checkpoint trained on it gets a warning); Middlebury and ETH3D "all" (their training scenes, the only ones with GT).
    """

    columns: tuple
    max_disparity: float | None = None
    split: str = "val"


_SCENE_FLOW_COLUMNS = (("EPE (px)", "epe"), ("Bad 1.0 (%)", "bad1"), ("Bad 2.0 (%)", "bad2"),
                       ("Bad 3.0 (%)", "bad3"), ("Density (%)", "density"))

BENCHMARKS = {
    # Table I: EPE and Bad 3.0 over 0 < gt < 192.
    "sceneflow": Benchmark(_SCENE_FLOW_COLUMNS, max_disparity=192, split="test"),
    "synthetic-layered": Benchmark(_SCENE_FLOW_COLUMNS, max_disparity=192),
    "synthetic-photo": Benchmark(_SCENE_FLOW_COLUMNS, max_disparity=192),
    # Tables II-III: KITTI 2012 Out-Noc/Out-All at 2-5 px and Avg; KITTI 2015 D1 on all and noc pixels.
    "kitti2012": Benchmark(tuple((f"{t}-{r}", f"bad{t}{s}") for t in (2, 3, 4, 5) for r, s in (("noc", "_noc"), ("all", "")))
                           # density over non-occluded GT pixels, as the 2012 devkit's evaluate_stereo.cpp
                           + (("Avg-Noc", "epe_noc"), ("Avg-All", "epe"), ("Density (%)", "density_noc"))),
    "kitti2015": Benchmark((("D1-bg", "d1_bg"), ("D1-fg", "d1_fg"), ("D1-all", "d1"), ("D1-bg noc", "d1_bg_noc"),
                            ("D1-fg noc", "d1_fg_noc"), ("D1-all noc", "d1_noc"), ("Density (%)", "density"))),
    "middlebury": Benchmark((("bad 2.0 nonocc", "bad2_noc"), ("avgerr nonocc", "epe_noc"), ("bad 2.0 all", "bad2"),
                             ("avgerr all", "epe"), ("Density (%)", "density")), split="all"),
    "eth3d": Benchmark((("bad 1.0 noc", "bad1_noc"), ("bad 2.0 noc", "bad2_noc"), ("avgerr noc", "epe_noc"),
                        ("bad 1.0 all", "bad1"), ("avgerr all", "epe"), ("Density (%)", "density")), split="all"),
    # The held-out real pair (Middlebury 2014 Motorcycle, quarter size, from scikit-image): all GT pixels.
    REAL_SCENE: Benchmark((("EPE (px)", "epe"), ("Bad 1.0 (%)", "bad1"), ("Bad 2.0 (%)", "bad2"),
                           ("Bad 3.0 (%)", "bad3"), ("Density (%)", "density"))),
}


class EvalError(Exception):
    """A problem the user can fix (missing root, unknown dataset, no weights)."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mafnet eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, choices=sorted(BENCHMARKS), help="benchmark to score on")
    p.add_argument("--root", default=None, help="dataset root (optional for the synthetic sets: generated from seeds)")
    p.add_argument("--checkpoint", default=None, help="MAFNet checkpoint (default: the shipped weights)")
    p.add_argument("--split", default=None,
                   help="train, val, all or test (default: test for sceneflow, all for middlebury/eth3d, val otherwise)")
    p.add_argument("--limit", type=int, default=None, help="score only the first N pairs")
    p.add_argument("--baselines", default="sgbm,bm", help="comma-separated OpenCV baselines (sgbm, bm) or 'none'")
    p.add_argument("--out", default=None, help="output directory (default: out/eval/DATASET)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--size", action=SizeAction, default=None,
                   help="HxW (or H W) image size of a generated synthetic validation set (default: the generator's)")
    p.add_argument("--length", type=int, default=50, help="pairs in a generated synthetic validation set")
    p.add_argument("--seed", type=int, default=None, help="seed of a generated synthetic validation set")
    p.add_argument("--dense", action="store_true",
                   help="score MAFNet's dense D1 as the paper's tables do (default: the estimator's output, whose "
                        "invalid pixels, saturated or without a right-image counterpart, are filled like holes)")
    p.add_argument("--resolution", choices=("F", "H", "Q"), default=None,
                   help="Middlebury image size (default H); scores are in full-resolution px at every size")
    return p


def load_dataset(args: argparse.Namespace):
    """The indexable dataset ``args`` names; EvalError with what to do when it cannot be read."""
    name = args.dataset
    generated = name in SYNTHETIC and args.root is None
    unused = [flag for flag, given in (("--size", args.size is not None), ("--seed", args.seed is not None),
                                       ("--length", args.length != 50)) if given and not generated]
    if name == REAL_SCENE:
        unused += [flag for flag, given in (("--root", args.root), ("--split", args.split)) if given]
    if unused:  # ignored, they would still be recorded in results.json as if they had shaped the run
        raise EvalError(f"{', '.join(unused)} {'does' if len(unused) == 1 else 'do'} not apply to {name}"
                        + (" read from --root" if name in SYNTHETIC else "") + ": "
                        + ("--size/--seed/--length shape a generated synthetic set" if name != REAL_SCENE
                           else "it is the one bundled scene"))
    if name == REAL_SCENE:
        from .data import load_real_scene

        return [load_real_scene()]
    if args.root is None and name not in SYNTHETIC:
        raise EvalError(f"--root is required for {name}: the directory holding the dataset as downloaded")
    root = None if args.root is None else Path(args.root).expanduser()
    if root is not None and not root.is_dir():
        raise EvalError(f"dataset root {root} does not exist or is not a directory")
    split = args.split or BENCHMARKS[name].split
    if split == "test" and name in ("kitti2012", "kitti2015", "middlebury", "eth3d"):
        raise EvalError(f"the {name} test split has no public ground truth: use --split val, train or all")
    from .data import build_dataset

    kw = {}
    if args.resolution is not None:
        if name != "middlebury":
            raise EvalError(f"--resolution is for middlebury (F, H, Q), not {name}")
        kw["resolution"] = args.resolution
    if root is None:
        kw["length"] = args.length
        if args.size is not None:
            kw["size"] = tuple(args.size)
        if args.seed is not None:
            kw["seed"] = args.seed
    try:
        return build_dataset(name, root=None if root is None else str(root), split=split, **kw)
    except (FileNotFoundError, ValueError) as exc:
        source = "generate it" if root is None else f"read it from {root}"
        raise EvalError(f"{name}: cannot {source}: {exc}") from exc


def training_overlap(metadata: dict, dataset: str, split: str) -> str | None:
    """A warning when the checkpoint was trained on the pairs being scored, else None.

    From its metadata (``training_data``, ``train_split``, written by ``mafnet train``; older
    checkpoints: their ``train_config``): the same split, or "all" on either side (it holds train
    and val); Middlebury and ETH3D have one set of scenes for every split. Test splits never
    overlap (no GT, never trained on). Trained on the dataset, split unknown: a "may" warning.
    """
    config = metadata.get("train_config") if isinstance(metadata.get("train_config"), dict) else {}
    trained = metadata.get("training_data") or config.get("datasets") or []
    if isinstance(trained, str):
        trained = [trained]
    train_split = metadata.get("train_split") or config.get("train_split")
    if dataset not in trained or "test" in (split, train_split):
        return None
    if train_split is None:
        return (f"the checkpoint was trained on {dataset} (split not recorded): it may have seen the scored "
                f"split {split!r}")
    if dataset in ("middlebury", "eth3d") or split == train_split or "all" in (split, train_split):
        return (f"the checkpoint was trained on {dataset} split {train_split!r}, which contains the scored split "
                f"{split!r}: these numbers are on training pairs")
    return None


def load_methods(args: argparse.Namespace) -> list:
    """MAFNet first, then the baselines; each has ``name`` and ``predict(left, right)``."""
    from .baselines import build_baselines
    from .checkpoint import CheckpointError
    from .inference import StereoEstimator

    try:
        baselines = build_baselines(args.baselines)
        est = StereoEstimator.load(args.checkpoint, device=args.device)
    except (FileNotFoundError, ValueError, CheckpointError) as exc:
        raise EvalError(str(exc)) from exc
    ckpt = Path(est.metadata.get("path", args.checkpoint or "")).name
    label = ", ".join(x for x in (ckpt, "dense D1" if args.dense else "") if x)
    method = DenseD1(est) if args.dense else est
    return [("MAFNet" + (f" ({label})" if label else ""), method)] + [(b.name, b) for b in baselines]


class DenseD1:
    """An estimator scored on its network's dense D1 (`StereoEstimator.predict_dense`)."""

    def __init__(self, estimator):
        self.estimator = estimator

    def predict(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        return self.estimator.predict_dense(left, right)


def score_sample(sample: dict, pred: np.ndarray, max_disparity: float | None, error_scale: float = 1.0,
                 clip_to: float | None = None) -> dict:
    """disparity_metrics of one prediction with every mask the sample carries.

    clip_to: clip the estimated (finite) disparities to [0, clip_to] first, as the Middlebury SDK's
    ``evaldisp`` does with ``maxdisp`` = the scene's ``ndisp`` at the images' resolution (its holes,
    NaN here, inf there, are not clipped)."""
    if clip_to is not None:
        pred = np.asarray(pred, dtype=np.float32)
        pred = np.where(np.isfinite(pred), np.clip(pred, 0, np.float32(clip_to)), pred)
    return disparity_metrics(pred, sample["disparity"], sample["valid"], max_disparity=max_disparity,
                             noc=sample.get("noc"), obj_map=sample.get("obj_map"), error_scale=error_scale)


def evaluate(dataset, methods: list, benchmark_name: str, limit: int | None = None, progress: bool = True,
             preview_path: Path | None = None) -> dict:
    """Run every method on every pair, score, aggregate. Returns the JSON-ready result dict."""
    from tqdm import tqdm

    bench = BENCHMARKS[benchmark_name]
    mode = BENCHMARK_AGGREGATION[benchmark_name]
    n = len(dataset) if limit is None else min(limit, len(dataset))
    if n == 0:
        raise EvalError(f"{benchmark_name}: the dataset has no pairs to score")
    rows = {name: [] for name, _ in methods}
    weights, size = [], (0, 0)
    error_scale = float(getattr(dataset, "error_scale", 1.0))  # Middlebury H/Q: full-resolution pixels
    first = None  # (sample, predictions) of the first pair: the preview, written once the run is complete
    for i in tqdm(range(n), desc=f"eval {benchmark_name}", disable=not progress, dynamic_ncols=True):
        try:
            sample = dataset[i]
        except (OSError, ValueError) as err:  # a truncated or wrong file in a downloaded dataset
            raise EvalError(f"{benchmark_name}: pair {i} cannot be read ({err}): download that file again") from None
        size = sample["disparity"].shape
        name = str(sample.get("name", f"{i:06d}"))
        weights.append(middlebury_weight(name) if benchmark_name == "middlebury" else 1.0)
        clip_to = sample.get("calib", {}).get("ndisp") if benchmark_name == "middlebury" else None
        preds = {}
        for method, model in methods:
            if i == 0:
                model.predict(sample["left"], sample["right"])  # warm-up, untimed (allocation, kernel selection)
            t0 = time.perf_counter()
            pred = model.predict(sample["left"], sample["right"])
            ms = 1000.0 * (time.perf_counter() - t0)
            preds[method] = pred
            rows[method].append({"name": name, "ms": ms, **score_sample(sample, pred, bench.max_disparity, error_scale,
                                                                        clip_to=clip_to)})
        if i == 0:
            first = (sample, preds)
    if preview_path is not None:
        write_preview(preview_path, *first)
    result = {
        "dataset": benchmark_name,
        "images": n,
        "image_size": [int(size[0]), int(size[1])],
        "aggregation": mode,
        "max_disparity": bench.max_disparity,
        "hole_filling": "KITTI devkit interpolateBackground",
        "error_scale": error_scale,
        "columns": [list(c) for c in bench.columns + (_TIME,)],
        "methods": {},
    }
    for method, per_image in rows.items():
        summary = aggregate(per_image, mode=mode, weights=weights if benchmark_name == "middlebury" else None)
        summary["ms"] = latency_stats([r["ms"] / 1e3 for r in per_image]).get("mean_ms", float("nan"))  # as bench
        result["methods"][method] = {"summary": summary, "per_image": per_image}
    return result


def write_preview(path: Path, sample: dict, preds: dict) -> None:
    """Left image, ground truth and each method's disparity, one colour scale, with a colour bar."""
    import cv2

    from .visualize import colorize_disparity, with_colorbar, write_image

    gt = np.where(sample["valid"], sample["disparity"], np.nan).astype(np.float32)
    finite = gt[np.isfinite(gt)]
    vmax = float(np.percentile(finite, 99)) if finite.size else 1.0
    tiles = [sample["left"].copy(), colorize_disparity(gt, 0.0, vmax)] + [colorize_disparity(p, 0.0, vmax) for p in preds.values()]
    labels = ["left", "ground truth"] + list(preds)
    for tile, label in zip(tiles, labels):
        cv2.putText(tile, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    grid = with_colorbar(np.concatenate(tiles, axis=0), 0.0, vmax, "disparity [px]")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_image(path, grid, rgb=True)
    except OSError as err:
        raise EvalError(f"cannot write the preview {path}: {err.strerror or err}") from None


def _fmt(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.2f}"


def format_table(result: dict, markdown: bool = False) -> str:
    """The summary table: one row per method, the benchmark's columns, runtime last."""
    headers = ["Method"] + [h for h, _ in result["columns"]]
    body = [[method] + [_fmt(m["summary"].get(key)) for _, key in result["columns"]]
            for method, m in result["methods"].items()]
    if markdown:
        lines = ["| " + " | ".join(headers) + " |", "|" + "|".join(["---"] + ["---:"] * (len(headers) - 1)) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in body]
        return "\n".join(lines)
    widths = [max(len(r[i]) for r in [headers] + body) for i in range(len(headers))]
    fmt = lambda r: "  ".join(c.ljust(widths[0]) if i == 0 else c.rjust(widths[i]) for i, c in enumerate(r))  # noqa: E731
    return "\n".join([fmt(headers), "-" * len(fmt(headers))] + [fmt(r) for r in body])


def describe(result: dict) -> str:
    """One line saying what was scored and how it was combined."""
    how = ("pooled over all pixels of all images" if result["aggregation"] == "pooled"
           else "per image, then averaged over images")
    rng = f", 0 < gt < {result['max_disparity']:g}" if result["max_disparity"] else ""
    h, w = result["image_size"]
    scale = result.get("error_scale", 1.0)
    px = "px" if scale == 1.0 else f"full-resolution px (image errors x {scale:g}, as MiddEval3 scores reduced sizes)"
    text = (f"{result['dataset']}: {result['images']} pairs ({h}x{w}, HxW), errors {how}{rng}; holes filled as the "
            f"KITTI devkit does; percentages in %, errors and thresholds in {px}; time per frame after one warm-up.")
    return text + (f"\nWARNING: {result['warning']}." if result.get("warning") else "")


def _json_safe(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return _json_safe(obj.item())
    return obj


def write_results(out: Path, result: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(_json_safe(result), indent=1) + "\n")
    md = [f"# mafnet eval: {result['dataset']}", "", describe(result), "", format_table(result, markdown=True), ""]
    (out / "results.md").write_text("\n".join(md))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out) if args.out else Path("out") / "eval" / args.dataset
    try:
        if args.limit is not None and args.limit < 1:
            raise EvalError(f"--limit {args.limit} must be >= 1")
        if args.length < 1:
            raise EvalError(f"--length {args.length} must be >= 1")
        try:  # before the run: an --out that cannot be written fails now, not after scoring
            out.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise EvalError(f"cannot create --out {out}: {err.strerror or err}") from None
        dataset = load_dataset(args)
        methods = load_methods(args)
        result = evaluate(dataset, methods, args.dataset, limit=args.limit, preview_path=out / "preview.png")
    except EvalError as exc:
        print(f"mafnet eval: {exc}", file=sys.stderr)
        return 2
    from .checkpoint import git_sha

    est = getattr(methods[0][1], "estimator", methods[0][1])
    split = args.split or BENCHMARKS[args.dataset].split
    warning = training_overlap(est.metadata, args.dataset, split)
    if warning:
        print(f"mafnet eval: warning: {warning}", file=sys.stderr)
        result["warning"] = warning
    result.update({"root": args.root, "split": split,
                   "checkpoint": est.metadata.get("path"), "device": str(est.device), "git_sha": git_sha()})
    if args.root is None and args.dataset.startswith("synthetic"):  # rendered here: which generator drew it
        from .data.synthetic import DATA_VERSION

        result["synthetic_data_version"] = DATA_VERSION
    write_results(out, result)
    print(describe(result))
    print(format_table(result))
    print(f"results: {out / 'results.json'}, {out / 'results.md'}, {out / 'preview.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
