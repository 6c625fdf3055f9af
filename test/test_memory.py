"""mafnet_ros.memory: frames reuse freed memory instead of page-faulting fresh mmaps (glibc).

Each case runs in a fresh interpreter: malloc settings are per process."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mafnet_ros.memory import glibc_malloc

ROOT = Path(__file__).resolve().parent.parent

FRAMES = """
import resource
import numpy as np
from mafnet_ros.inference import StereoEstimator
from mafnet_ros.memory import retain_freed_memory
est = StereoEstimator.load(device="cpu", num_threads=2)
left = np.random.default_rng(0).integers(0, 255, (256, 512, 3), dtype=np.uint8)
right = np.roll(left, -8, 1)
est.predict(left, right)
est.predict(left, right)
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(3):
    est.predict(left, right)
print(retain_freed_memory(), (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 3)
"""

# Threads that allocate and exit first (their arenas go to glibc's free list, as rclpy's and
# OpenBLAS's threads leave them), then a fresh thread's 100 MiB block: from the main heap, or mmapped
# (bit 1 of the chunk's size field, the word before the pointer: glibc's IS_MMAPPED).
ARENAS = """
import ctypes, os, sys, threading
from mafnet_ros.memory import reexec_with_retained_memory
reexec_with_retained_memory()
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
def touch():
    libc.free(libc.malloc(1 << 20))
for _ in range(4):
    t = threading.Thread(target=touch); t.start(); t.join()
out = {}
def big():
    p = libc.malloc(100 << 20)
    out["mmapped"] = bool(ctypes.c_size_t.from_address(p - ctypes.sizeof(ctypes.c_size_t)).value & 2)
    libc.free(p)
t = threading.Thread(target=big); t.start(); t.join()
# the environment is the user's again (children get glibc's defaults)
print(os.environ.get("GLIBC_TUNABLES", "-") + "|" + os.environ.get("MAFNET_MALLOC_REEXEC", "-"), out["mmapped"])
"""


def _run(script: str, retain: bool) -> list[str]:
    env = dict(os.environ, MAFNET_RETAIN_FREED_MEMORY="1" if retain else "0",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("GLIBC_TUNABLES", None)
    env.pop("MAFNET_MALLOC_REEXEC", None)
    res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return res.stdout.split()[-2:]


needs_glibc = pytest.mark.skipif(glibc_malloc() is None, reason="glibc malloc settings only")


@needs_glibc
def test_estimator_frames_reuse_the_heap():
    """A CPU StereoEstimator applies the settings in-process: the second and later frames at one
    size page-fault nothing (glibc's default: ~25k minor faults per frame at 256x512)."""
    applied, faults = _run(FRAMES, retain=True)
    applied_off, faults_off = _run(FRAMES, retain=False)
    assert applied == "True" and applied_off == "False"
    assert float(faults_off) > 2000, f"glibc's default should fault in each frame's large blocks ({faults_off})"
    # measured: 0 (now and then ~1.5k, a heap extension) against ~25k
    assert float(faults) < float(faults_off) / 5, (faults, faults_off)


@needs_glibc
def test_reexec_gives_every_thread_the_main_heap():
    """In-process settings cannot reach threads that reuse an exited thread's arena; the re-exec
    with GLIBC_TUNABLES (what the node's main does) can: a 100 MiB block of a fresh thread comes
    from the heap. Without it (opt-out), glibc mmaps it: the check can tell the two apart."""
    env, mmapped = _run(ARENAS, retain=True)
    assert mmapped == "False" and env == "-|-"
    env_off, mmapped_off = _run(ARENAS, retain=False)
    assert mmapped_off == "True" and env_off == "-|-"
