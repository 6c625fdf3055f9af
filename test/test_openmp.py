"""The node and the `mafnet` commands set libgomp's spin count before torch loads it
(mafnet_ros/openmp.py); importing the package does not."""
import os
import re
import subprocess
import sys

import pytest
import torch  # noqa: F401 - loads its OpenMP runtime into this process, for the marker below

# Whether torch runs on GNU OpenMP here is a fact about the install, read once: where it does,
# libgomp's report must appear and every test below can fail.
pytestmark = pytest.mark.skipif(not any("libgomp" in line for line in open("/proc/self/maps")),
                                reason="torch does not run on GNU OpenMP (libgomp) here")

CHILD = ("{first}; import torch; torch.ones(64, 64) @ torch.ones(64, 64); import os; "
         "print('env', os.environ.get('GOMP_SPINCOUNT'))")
LIMIT = "from mafnet_ros.openmp import limit_spinning; limit_spinning()"


def run(args, **env):
    base = {k: v for k, v in os.environ.items() if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY", "MAFNET_GOMP_SPINCOUNT")}
    return subprocess.run([sys.executable] + args, capture_output=True, text=True, timeout=120,
                          env={**base, "OMP_DISPLAY_ENV": "VERBOSE", **env})


def reported(r) -> str:
    """libgomp's own report of the GOMP_SPINCOUNT it read (OMP_DISPLAY_ENV)."""
    out = r.stdout + r.stderr
    assert "OPENMP DISPLAY ENVIRONMENT" in out, out[-2000:]
    return re.search(r"GOMP_SPINCOUNT = '(\d+)'", out).group(1)


def spin_count(first=LIMIT, **env):
    """(libgomp's spin count, the child's GOMP_SPINCOUNT variable, stderr)."""
    r = run(["-c", CHILD.format(first=first)], **env)
    assert r.returncode == 0, r.stderr[-2000:]
    return reported(r), r.stdout.split("env ")[-1].strip(), r.stderr


def test_spin_count_is_limited_before_torch_loads():
    assert spin_count()[:2] == ("10000", "10000")
    assert spin_count(first="import mafnet_ros.ros.launch_params")[:2] == ("300000", "None")  # importing changes nothing


def test_the_users_choice_wins():
    assert spin_count(GOMP_SPINCOUNT="5000")[0] == "5000"
    assert spin_count(MAFNET_GOMP_SPINCOUNT="2000")[0] == "2000"
    assert spin_count(MAFNET_GOMP_SPINCOUNT="default")[:2] == ("300000", "None")  # libgomp's own default
    assert spin_count(OMP_WAIT_POLICY="PASSIVE")[1] == "None"


def test_too_late_or_bad_value_leaves_libgomp_alone():
    assert spin_count(first="import torch; " + LIMIT)[:2] == ("300000", "None")  # torch came first
    count, env, err = spin_count(MAFNET_GOMP_SPINCOUNT="lots")
    assert (count, env) == ("300000", "None") and "MAFNET_GOMP_SPINCOUNT='lots' ignored" in err


def test_the_programs_set_it():
    """`mafnet` (a subcommand that loads torch, then fails on its input), the node program
    (failing on a missing model after loading torch, re-executed in between) and
    `python -m mafnet_ros.train` (what torchrun runs)."""
    r = run(["-m", "mafnet_ros.cli", "predict", "/nonexistent/l.png", "/nonexistent/r.png", "-o", "/nonexistent/d.npy"])
    assert r.returncode == 1 and reported(r) == "10000", r.stderr[-2000:]
    r = run(["-m", "mafnet_ros.ros.entry", "--ros-args", "-p", "model_path:=/nonexistent/m.pt", "-r", "__ns:=/t_omp"])
    assert r.returncode == 1 and reported(r) == "10000", r.stderr[-2000:]
    r = run(["-m", "mafnet_ros.train", "--preset", "no-such-preset"])  # torchrun's form: imports torch, then exits 2
    assert r.returncode == 2 and reported(r) == "10000", r.stderr[-2000:]
