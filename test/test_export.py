"""ONNX export: dynamic sizes, parity with torch (mean abs difference < 1e-3 px)."""
import re
import subprocess
import sys

import numpy as np
import pytest

from mafnet_ros.checkpoint import load_checkpoint
from mafnet_ros.export import check_parity


@pytest.fixture(scope="module")
def exported(random_checkpoint, tmp_path_factory):
    """`mafnet export` as a user runs it (small sizes to stay fast): its file and what it printed."""
    path = tmp_path_factory.mktemp("onnx") / "m.onnx"
    r = subprocess.run([sys.executable, "-m", "mafnet_ros.cli", "export", "--out", str(path), "--checkpoint",
                        str(random_checkpoint), "--height", "64", "--width", "128", "--check-sizes", "64x128,96x160"],
                       capture_output=True, text=True, timeout=600)
    return path, r


@pytest.fixture(scope="module")
def onnx_model(random_checkpoint, exported):
    model, _ = load_checkpoint(random_checkpoint)
    return model, exported[0]


def test_export_command_reports_parity(exported):
    path, r = exported
    assert r.returncode == 0, r.stdout + r.stderr
    assert path.is_file() and path.stat().st_size > 1e6
    assert "parity OK" in r.stdout and "64x128" in r.stdout and "96x160" in r.stdout
    worst = max(float(m) for m in re.findall(r"mean \|onnx - torch\| = ([0-9.e+-]+) px", r.stdout))
    assert worst < 1e-3


def test_export_command_refuses_a_bad_checkpoint_clearly(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    r = subprocess.run([sys.executable, "-m", "mafnet_ros.cli", "export", "--out", str(tmp_path / "x.onnx"),
                        "--checkpoint", str(bad)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "mafnet export:" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x.onnx").exists()
    r = subprocess.run([sys.executable, "-m", "mafnet_ros.cli", "export", "--out", str(tmp_path / "x.onnx"),
                        "--check-sizes", "64by128"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "HEIGHTxWIDTH" in r.stderr


def test_onnx_parity_at_several_sizes(onnx_model):
    model, path = onnx_model
    rows = check_parity(model, path, sizes=((64, 128), (96, 160), (128, 64)))
    for r in rows:
        assert r["mean_abs_px"] < 1e-3, r


def test_onnxruntime_backend_matches_torch_backend(random_checkpoint, tmp_path, monkeypatch):
    monkeypatch.setenv("MAFNET_CACHE", str(tmp_path))
    from mafnet_ros.inference import StereoEstimator

    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (50, 250, 3), dtype=np.uint8)
    right = np.roll(left, -4, 1)
    a = StereoEstimator.load(random_checkpoint, device="cpu").predict(left, right)
    b = StereoEstimator.load(random_checkpoint, device="cpu", backend="onnxruntime").predict(left, right)
    both = np.isfinite(a) & np.isfinite(b)
    assert both.mean() > 0.5 * np.isfinite(a).mean()
    assert np.abs(a[both] - b[both]).mean() < 1e-3
    assert list(tmp_path.glob("*.onnx")), "the export is cached"


def test_tensorrt_keeps_its_engines(monkeypatch, tmp_path):
    """Where onnxruntime has TensorRT, its engines (one per input shape, minutes to build) are cached
    beside the exported model; CUDA follows, the CPU last; a CPU device asks for the CPU only."""
    import onnxruntime as ort

    from mafnet_ros.export import providers_for

    monkeypatch.setattr(ort, "get_available_providers", lambda: [
        "TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"])
    trt, cuda, cpu = providers_for("cuda", engine_cache=tmp_path / "m.trt")
    assert trt[0] == "TensorrtExecutionProvider" and trt[1]["trt_engine_cache_enable"] is True
    assert trt[1]["trt_engine_cache_path"] == str(tmp_path / "m.trt") and (cuda, cpu) == (
        "CUDAExecutionProvider", "CPUExecutionProvider")
    assert providers_for("cpu", engine_cache=tmp_path) == ["CPUExecutionProvider"]
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CPUExecutionProvider"])
    assert providers_for("cuda", engine_cache=tmp_path) == ["CPUExecutionProvider"]
