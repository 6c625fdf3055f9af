"""glibc malloc settings for CPU inference: keep freed memory for the next frame.

Why: on the CPU a 384x1248 frame allocates ~0.8 GB of activations, in blocks of up to 92 MB (the
aggregation's 384-channel 1/4-resolution tensors, two volumes per image). glibc serves blocks
above its mmap threshold (at most 32 MiB) with a fresh ``mmap`` and unmaps them on free, so every
frame page-faults all of them in again: measured on the 2-core Xeon, ~200k minor faults per frame
and a quarter of the fp32 frame time (median 812 -> 657 ms eager, 742 -> 606 ms torch.compile;
``notes/bench/cpu_retain_ab_{0,1}.txt``). The settings that stop it:

- ``mmap_max = 0``: large blocks come from the heap;
- ``trim_threshold = 2 GiB``: freed heap is kept, not returned;
- ``arena_max = 1``: every thread allocates from the main heap. A thread's own arena serves blocks
  above its 64 MiB heap size with mmap whatever the other settings, and the node runs the network
  in a worker thread. This one only works reliably from process start: glibc hands a new thread
  an arena that an exited thread left, or one of those already made, before it looks at the limit
  (measured in the node process with the settings applied in-process after its imports: 138k
  faults per frame at 384x1248; through ``GLIBC_TUNABLES`` at start: 0).

So the node program re-executes itself once with :data:`GLIBC_TUNABLES` (:func:`reexec_with_retained_memory`,
the first thing :mod:`mafnet_ros.ros.entry` does, before the heavy imports: same PID), and a CPU ``StereoEstimator``
applies the same settings in-process with ``mallopt`` (:func:`retain_freed_memory`), which is
enough where the network runs in the main thread (``mafnet bench``, ``eval``, ``predict``). The
cost: the process keeps its peak heap (RSS does not fall back after a frame, as with PyTorch's
CUDA caching allocator), and threads share one malloc lock. ``MAFNET_RETAIN_FREED_MEMORY=0`` in
the environment turns both off (for a host application that needs its RSS to shrink). ``mafnet
train`` leaves malloc alone: its 128x256 crops gain nothing (1.29 vs 1.33 it/s, batch 4, bf16).
No-ops where the C library is not glibc (musl, macOS) or another allocator is preloaded.
"""
from __future__ import annotations

import ctypes
import os
import sys

GLIBC_TUNABLES = "glibc.malloc.arena_max=1:glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=2147483647"
_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8  # glibc <malloc.h>
_REEXEC_MARK = "MAFNET_MALLOC_REEXEC"
_retained: bool | None = None


def _wanted() -> bool:
    return os.environ.get("MAFNET_RETAIN_FREED_MEMORY", "1") != "0"


def glibc_malloc():
    """The C library if it is glibc's malloc that serves this process, else None."""
    if not sys.platform.startswith("linux"):
        return None
    if any(a in os.environ.get("LD_PRELOAD", "") for a in ("jemalloc", "tcmalloc", "mimalloc")):
        return None  # another allocator, which keeps freed memory on its own
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018 - glibc only (AttributeError on musl, macOS)
    except (OSError, AttributeError):
        return None
    return libc


def retain_freed_memory() -> bool:
    """Apply the settings in-process (``mallopt``), once; returns whether they are in force.

    ``arena_max`` then holds only for threads that get their arena afterwards (module docstring)."""
    global _retained
    if _retained is None:
        libc = glibc_malloc() if _wanted() else None
        _retained = libc is not None and all(libc.mallopt(p, v) == 1 for p, v in (
            (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, 2**31 - 1), (_M_ARENA_MAX, 1)))
    return _retained


def reexec_with_retained_memory() -> None:
    """Re-execute this process (``os.execve``, same PID and arguments) with :data:`GLIBC_TUNABLES`
    in its environment, unless turned off or not glibc's; returns only when it does nothing, or
    in the re-executed process. Call it before anything else has run.

    Only this process gets the settings: once re-executed, the environment is put back as it was
    (glibc read the tunables at start), so child processes (torch.compile's workers, say) run
    with glibc's defaults. Tunables the user had set are kept and win over ours.
    """
    if _REEXEC_MARK in os.environ:  # the re-executed process: restore the user's environment
        before = os.environ.pop(_REEXEC_MARK)
        if before.startswith("set:"):
            os.environ["GLIBC_TUNABLES"] = before[4:]
        else:
            os.environ.pop("GLIBC_TUNABLES", None)
        return
    if not _wanted() or glibc_malloc() is None:
        return
    env = dict(os.environ)
    user = env.get("GLIBC_TUNABLES")
    env["GLIBC_TUNABLES"] = ":".join(t for t in (GLIBC_TUNABLES, user) if t)  # later entries win
    env[_REEXEC_MARK] = "unset" if user is None else f"set:{user}"  # also: once, even if glibc ignores them
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable] + sys.orig_argv[1:], env)


def release_free_heap() -> None:
    """Return malloc's free heap pages to the kernel (glibc ``malloc_trim``; a no-op elsewhere)."""
    libc = glibc_malloc()
    if libc is not None:
        libc.malloc_trim(0)
