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

10 000 costs 0-10% on an idle machine and cuts the latency by half beside a training run (which
itself ran with libgomp's default) and by a quarter beside single-threaded busy processes;
beside another spinning multi-threaded OpenMP process it is 13-24% slower than the default. A
dedicated CPU can use ``MAFNET_GOMP_SPINCOUNT=default``; a crowded one may prefer 1000.

libgomp reads the variable once, when it is loaded (the first ``import torch``), so
:func:`limit_spinning` runs first thing in this package's programs: the node (``mafnet_stereo``,
``mafnet_ros/ros/entry.py``), the ``mafnet`` command line (``mafnet_ros/cli.py``) and
``python -m mafnet_ros.train`` (torchrun's form of ``mafnet train``). Importing
the package changes nothing (a launch file that imports it must not change the environment of
the other nodes it starts); a Python program using ``StereoEstimator`` can call
:func:`limit_spinning` before it imports torch, or set ``GOMP_SPINCOUNT`` itself. A user's own
``GOMP_SPINCOUNT`` or ``OMP_WAIT_POLICY`` wins; ``MAFNET_GOMP_SPINCOUNT`` sets another count
(``default`` leaves libgomp's). The programs' child processes inherit the setting.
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
