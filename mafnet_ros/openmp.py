"""OpenMP's wait policy for CPUs that other processes share, as a robot's do.

torch's CPU build runs its intra-op threads on GNU OpenMP (libgomp). A thread that reaches a
barrier first spins before it sleeps, by default for 300 000 iterations (``GOMP_SPINCOUNT``).
When other processes keep the cores busy, the spinning thread burns the time slice its
descheduled partner needs, so every barrier can cost a scheduler tick. Measured on this
project's 2-core machine by ``notes/bench/omp_spin_contention.py`` (``StereoEstimator.predict``
at 256x512, 2 threads, median ms; notes/bench/omp_spin_contention_*.txt):

    setting            idle      beside training  beside 2 single-thread  beside 2-thread torch
    libgomp default    165-186   810              537                     357-385
    10000 (ours)       175-196   419              416                     436-443
    1000               206-234   338              336                     347-359
    PASSIVE (OMP)      205-227   371              389                     337-383

10 000 costs little or nothing on an idle machine (384x1248, two runs each: 596-690 vs 647-650 ms) and
halves the latency beside a training run or single-threaded nodes; beside another
spinning multi-threaded OpenMP process it is 15% slower than the default. A dedicated CPU can
use ``MAFNET_GOMP_SPINCOUNT=default``; a crowded one may prefer 1000.

libgomp reads the variable once, when it is loaded (the first ``import torch``), so
:func:`limit_spinning` runs from ``mafnet_ros/__init__.py``, before any torch import of ours.
A user's own ``GOMP_SPINCOUNT`` or ``OMP_WAIT_POLICY`` wins; ``MAFNET_GOMP_SPINCOUNT`` sets
another count (``default`` leaves libgomp's). Child processes inherit the setting.
"""
from __future__ import annotations

import os
import sys
import warnings

SPIN_COUNT = "10000"


def limit_spinning() -> bool:
    """Set ``GOMP_SPINCOUNT`` for libgomp unless the user chose a policy or torch is already
    imported (too late: libgomp has read its environment). Returns whether it set it."""
    if "GOMP_SPINCOUNT" in os.environ or "OMP_WAIT_POLICY" in os.environ or "torch" in sys.modules:
        return False
    count = os.environ.get("MAFNET_GOMP_SPINCOUNT", SPIN_COUNT).strip()
    if count.lower() == "default":
        return False
    if not count.isdigit():
        warnings.warn(f"MAFNET_GOMP_SPINCOUNT={count!r} ignored: give a count of iterations or 'default'", stacklevel=2)
        return False
    os.environ["GOMP_SPINCOUNT"] = count
    return True
