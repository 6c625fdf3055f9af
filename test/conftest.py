"""Shared fixtures. Tests keep torch to one thread: the machine has two cores and other work."""
import os
import sys
import tempfile

import pytest
import torch

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
torch.set_num_threads(1)
# The suite's own $MAFNET_CACHE, never the user's: the photos it segments once (seconds each) are read
# back by its subprocesses (training runs, signals); removed when the run ends.
_CACHE = tempfile.TemporaryDirectory(prefix="mafnet-test-cache-")
os.environ["MAFNET_CACHE"] = _CACHE.name


@pytest.fixture(scope="session")
def random_checkpoint(tmp_path_factory):
    """A checkpoint of a freshly initialised (seeded) MAFNet, for tests that need any weights."""
    from mafnet_ros.checkpoint import save_checkpoint
    from mafnet_ros.model import MAFNet, MAFNetConfig

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "random.pt"
    save_checkpoint(MAFNet(MAFNetConfig(variant="mafnet")), path, metadata={"note": "random weights for tests"})
    return path


@pytest.fixture(scope="session")
def onnx_cache(tmp_path_factory):
    """One ``$MAFNET_CACHE`` for the tests that run ``random_checkpoint`` with the onnxruntime
    backend (bench's onnxruntime rows, the backend parity test, the node's): the first exports it
    (minutes on a slow CPU), the others open that cached file."""
    return tmp_path_factory.mktemp("mafnet_cache")


def pytest_collection_modifyitems(config, items):
    from mafnet_ros.inference import default_weights_path

    if default_weights_path().is_file():
        return
    reason = f"the shipped weights {default_weights_path()} are not installed (train them with `mafnet train`)"
    for item in items:
        if "needs_weights" in item.keywords:
            item.add_marker(pytest.mark.skip(reason=reason))
