"""$MAFNET_CACHE and the whole-or-nothing publish of a cached file."""
import os
import time
from pathlib import Path

import pytest

from mafnet_ros.cache import STALE_TMP_S, cache_dir, publish


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("MAFNET_CACHE", str(tmp_path / "c"))
    assert cache_dir() == tmp_path / "c"
    for unset in (None, ""):  # unset or empty: the default, not the working directory
        if unset is None:
            monkeypatch.delenv("MAFNET_CACHE")
        else:
            monkeypatch.setenv("MAFNET_CACHE", unset)
        assert cache_dir() == Path.home() / ".cache" / "mafnet_ros"


def test_publish_is_whole_or_nothing(tmp_path):
    target = tmp_path / "sub" / "entry.bin"
    seen = []

    def write(tmp):
        seen.append(tmp)
        assert tmp.parent == target.parent and not target.exists()  # beside it, not yet published
        tmp.write_bytes(b"complete")

    assert publish(target, write) == target and target.read_bytes() == b"complete"
    assert not seen[0].exists()

    def fails(tmp):
        tmp.write_bytes(b"half")
        raise RuntimeError("parity check failed")

    with pytest.raises(RuntimeError, match="parity"):
        publish(target, fails)
    assert target.read_bytes() == b"complete"  # the old entry stays; no temporary file is left
    assert sorted(p.name for p in target.parent.iterdir()) == ["entry.bin"]


def test_publish_removes_only_stale_temporary_files(tmp_path):
    """A writer killed mid-write leaves its temporary file: removed once older than STALE_TMP_S; a
    younger one may belong to a writer still running, and stays."""
    target = tmp_path / "entry.bin"
    stale, fresh = tmp_path / "entry.bin.111-dead.tmp", tmp_path / "entry.bin.222-live.tmp"
    other = tmp_path / "other.bin.333-dead.tmp"
    for p in (stale, fresh, other):
        p.write_bytes(b"partial")
    old = time.time() - STALE_TMP_S - 60
    os.utime(stale, (old, old))
    os.utime(other, (old, old))
    publish(target, lambda tmp: tmp.write_bytes(b"x"))
    assert not stale.exists() and fresh.exists() and other.exists()  # another entry's files are its own
