"""What the package computes once and reuses across processes, and how a cached file is published.

``$MAFNET_CACHE`` (default ``~/.cache/mafnet_ros``) holds the ONNX exports of the onnxruntime
backend (:func:`mafnet_ros.export.cache_path`) and the segmentations of the synthetic data's
photos (:mod:`mafnet_ros.data.synthetic`). Each entry's name carries a digest of everything it
depends on, so a stale entry is never read: a changed input makes a new name. Deleting the folder
is always safe. Torch- and ROS-free.
"""
from __future__ import annotations

import os
import time
import uuid
from pathlib import Path
from typing import Callable

STALE_TMP_S = 3600.0
"""A temporary file older than this was left by a writer that died: removed by the next publish."""


def cache_dir() -> Path:
    """``$MAFNET_CACHE``, else ``~/.cache/mafnet_ros`` (not created here)."""
    return Path(os.environ.get("MAFNET_CACHE") or Path.home() / ".cache" / "mafnet_ros")


def publish(path, write: Callable[[Path], None]) -> Path:
    """Write ``path`` whole or not at all: ``write(tmp)`` fills a temporary file of its own beside
    ``path``, which is then renamed onto it (``os.replace``, atomic on one filesystem).

    Concurrent writers of one path (two nodes starting, the ranks of a DDP run) each publish a
    complete file and readers never see a partial one. When ``write`` raises, its temporary file
    is removed and nothing is published. Temporary files of writers killed over
    :data:`STALE_TMP_S` ago are removed on the way."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in path.parent.glob(f"{path.name}.*.tmp"):
        try:
            if time.time() - stale.stat().st_mtime > STALE_TMP_S:
                stale.unlink()
        except OSError:  # another writer removed or renamed it first
            pass
    tmp = path.with_name(f"{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
