"""mafnet_ros sets libgomp's spin count before torch loads it (mafnet_ros/openmp.py)."""
import os
import re
import subprocess
import sys

import pytest

CHILD = "import {first}; import torch; torch.ones(64, 64) @ torch.ones(64, 64); import os; print('env', os.environ.get('GOMP_SPINCOUNT'))"


def spin_count(first="mafnet_ros, torch", **env):
    """libgomp's own report of its GOMP_SPINCOUNT (OMP_DISPLAY_ENV), and the child's variable."""
    base = {k: v for k, v in os.environ.items() if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY", "MAFNET_GOMP_SPINCOUNT")}
    r = subprocess.run([sys.executable, "-c", CHILD.format(first=first)], capture_output=True, text=True, timeout=120,
                       env={**base, "OMP_DISPLAY_ENV": "VERBOSE", **env})
    assert r.returncode == 0, r.stderr[-2000:]
    if "OPENMP DISPLAY ENVIRONMENT" not in r.stdout + r.stderr:
        pytest.skip("torch does not run on GNU OpenMP here")
    reported = re.search(r"GOMP_SPINCOUNT = '(\d+)'", r.stdout + r.stderr)
    return reported.group(1), r.stdout.split("env ")[-1].strip(), r.stderr


def test_spin_count_is_limited_before_torch_loads():
    assert spin_count()[:2] == ("10000", "10000")


def test_the_users_choice_wins():
    assert spin_count(GOMP_SPINCOUNT="5000")[0] == "5000"
    assert spin_count(MAFNET_GOMP_SPINCOUNT="2000")[0] == "2000"
    assert spin_count(MAFNET_GOMP_SPINCOUNT="default")[:2] == ("300000", "None")  # libgomp's own default
    assert spin_count(OMP_WAIT_POLICY="PASSIVE")[1] == "None"


def test_too_late_or_bad_value_leaves_libgomp_alone():
    assert spin_count(first="torch, mafnet_ros")[:2] == ("300000", "None")  # torch came first
    reported, env, err = spin_count(MAFNET_GOMP_SPINCOUNT="lots")
    assert (reported, env) == ("300000", "None") and "MAFNET_GOMP_SPINCOUNT='lots' ignored" in err
