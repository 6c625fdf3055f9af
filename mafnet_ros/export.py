"""`mafnet export --out model.onnx`: ONNX export with dynamic height and width, checked against torch.

The graph takes ``left``, ``right`` (B x 3 x H x W float RGB in [0, 255], H and W multiples of 32)
and returns ``disparity`` (D1) and ``confidence``, both B x 1 x H x W. AFFA runs through its
matrix-product DFT (``MAFNet.set_exportable``), which equals torch.fft and, unlike it, runs in
onnxruntime at any size. Also home of :class:`OnnxRuntimeModel`, the ``onnxruntime`` backend of
StereoEstimator (exported on first use and cached).
"""
from __future__ import annotations

import argparse
import copy
import hashlib
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from .model import MAFNet

OPSET = 18


class ExportWrapper(torch.nn.Module):
    """(left, right) -> (D1, confidence): the eval outputs as a tuple, for ONNX."""

    def __init__(self, model: MAFNet):
        super().__init__()
        self.model = copy.deepcopy(model).eval().cpu().set_exportable(True)

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        out = self.model(left, right, aux=True)
        return out["d1"], out["confidence"]


def export_onnx(model: MAFNet, path, height: int = 256, width: int = 512) -> Path:
    """Export ``model`` to ``path`` with dynamic batch-1 height and width (multiples of 32)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    wrapper = ExportWrapper(model).eval()
    example = (torch.rand(1, 3, height, width) * 255, torch.rand(1, 3, height, width) * 255)
    h32 = torch.export.Dim("h32", min=1, max=128)
    w32 = torch.export.Dim("w32", min=1, max=128)
    shape = {2: 32 * h32, 3: 32 * w32}
    tmp = path.with_name(path.name + ".tmp")
    with torch.no_grad():
        program = torch.onnx.export(wrapper, example, dynamic_shapes=({**shape}, {**shape}), input_names=["left", "right"],
                                    output_names=["disparity", "confidence"], opset_version=OPSET, dynamo=True,
                                    external_data=False, verbose=False)
        program.save(str(tmp))
    os.replace(tmp, path)
    return path


def providers_for(device: torch.device | str = "cpu", engine_cache: Path | None = None) -> list:
    """onnxruntime execution providers: TensorRT and CUDA first where available and asked for.

    TensorRT builds an engine per input shape (minutes); with ``engine_cache`` (a folder) it keeps
    them there (``trt_engine_cache_enable``), so only the first run at a camera's size pays for the
    build. Its precision stays fp32 (TensorRT's default), as the backend's rows say."""
    import onnxruntime as ort

    available = ort.get_available_providers()
    wanted = ["CPUExecutionProvider"]
    if torch.device(device).type == "cuda":
        wanted = ["TensorrtExecutionProvider", "CUDAExecutionProvider"] + wanted
    chosen: list = [p for p in wanted if p in available]
    if engine_cache is not None and "TensorrtExecutionProvider" in chosen:
        Path(engine_cache).mkdir(parents=True, exist_ok=True)
        opts = {"trt_engine_cache_enable": True, "trt_engine_cache_path": str(engine_cache)}
        chosen[chosen.index("TensorrtExecutionProvider")] = ("TensorrtExecutionProvider", opts)
    return chosen


class OnnxRuntimeModel:
    """An exported MAFNet run by onnxruntime; called like the torch model's (d1, confidence)."""

    def __init__(self, path, device="cpu", num_threads: int = 0):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        if num_threads:
            opts.intra_op_num_threads = int(num_threads)
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.path = Path(path)
        self.session = ort.InferenceSession(str(path), sess_options=opts,
                                            providers=providers_for(device, engine_cache=self.path.with_suffix(".trt")))

    @classmethod
    def for_model(cls, model: MAFNet, metadata: dict | None = None, device="cpu", num_threads: int = 0) -> "OnnxRuntimeModel":
        """Export ``model`` once into the cache (keyed by its weights) and open it."""
        digest = hashlib.sha1()
        for k, v in model.state_dict().items():
            digest.update(k.encode())
            digest.update(v.detach().cpu().contiguous().numpy().tobytes())
        cache = Path(os.environ.get("MAFNET_CACHE", Path.home() / ".cache" / "mafnet_ros"))
        path = cache / f"mafnet-{model.config.variant}-{digest.hexdigest()[:16]}-opset{OPSET}.onnx"
        if not path.is_file():
            export_onnx(model, path)
        return cls(path, device=device, num_threads=num_threads)

    def __call__(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d1, conf = self.session.run(None, {"left": left.cpu().numpy(), "right": right.cpu().numpy()})
        return torch.from_numpy(d1).to(left.device), torch.from_numpy(conf).to(left.device)


def check_parity(model: MAFNet, onnx_path, sizes=((256, 512), (320, 480))) -> list[dict]:
    """Mean / max absolute difference of ONNX Runtime against torch at each size (H, W)."""
    ort_model = OnnxRuntimeModel(onnx_path)
    model = model.eval().cpu()
    rows = []
    gen = torch.Generator().manual_seed(0)
    for h, w in sizes:
        left = torch.rand(1, 3, h, w, generator=gen) * 255
        right = torch.roll(left, -4, dims=3)
        with torch.no_grad():
            ref = model(left, right)
        t0 = time.perf_counter()
        d1, _ = ort_model(left, right)
        dt = time.perf_counter() - t0
        diff = (d1 - ref).abs()
        rows.append({"size": f"{h}x{w}", "mean_abs_px": float(diff.mean()), "max_abs_px": float(diff.max()), "ort_ms": dt * 1000})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mafnet export", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="ONNX file to write")
    p.add_argument("--checkpoint", help="checkpoint (default: the shipped weights)")
    p.add_argument("--variant", default="mafnet", help="variant of the fresh model used when no weights exist")
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--width", type=int, default=512)
    p.add_argument("--tolerance", type=float, default=1e-3, help="max mean abs difference in px")
    p.add_argument("--check-sizes", default="256x512,320x480",
                   help="HEIGHTxWIDTH list at which onnxruntime is compared with torch (default %(default)s)")
    args = p.parse_args(argv)
    try:
        sizes = [tuple(int(v) for v in item.lower().split("x")) for item in args.check_sizes.split(",") if item.strip()]
        if not sizes or any(len(s) != 2 or min(s) < 32 for s in sizes):
            raise ValueError
    except ValueError:
        p.error(f"--check-sizes {args.check_sizes!r}: expected HEIGHTxWIDTH[,HEIGHTxWIDTH...], each at least 32x32")
    from .checkpoint import CheckpointError, load_checkpoint
    from .inference import default_weights_path
    from .model import MAFNetConfig

    try:
        if args.checkpoint:
            model, _ = load_checkpoint(args.checkpoint)
        elif default_weights_path().is_file():
            model, _ = load_checkpoint(default_weights_path())
        else:
            print("mafnet export: no shipped weights are installed; exporting a freshly initialised "
                  f"{args.variant!r} model", file=sys.stderr)
            torch.manual_seed(0)
            model = MAFNet(MAFNetConfig(variant=args.variant))
    except CheckpointError as exc:
        print(f"mafnet export: {exc}", file=sys.stderr)
        return 1
    t0 = time.perf_counter()
    path = export_onnx(model, args.out, args.height, args.width)
    print(f"exported {path} in {time.perf_counter() - t0:.1f} s (opset {OPSET}, dynamic height and width)")
    rows = check_parity(model, path, sizes)
    worst = max(r["mean_abs_px"] for r in rows)
    for r in rows:
        print(f"  {r['size']:>9}: mean |onnx - torch| = {r['mean_abs_px']:.2e} px, max {r['max_abs_px']:.2e} px, "
              f"onnxruntime {r['ort_ms']:.0f} ms")
    if worst > args.tolerance:
        print(f"mafnet export: parity check FAILED ({worst:.2e} px > {args.tolerance})", file=sys.stderr)
        return 1
    print(f"parity OK (mean abs difference {worst:.2e} px <= {args.tolerance})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
