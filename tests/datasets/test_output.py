"""Where a sample set is written: --overwrite replaces only a set, atomically, one writer at a time."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from uvilar.datasets.output import check_set_output, is_sample_set, output_lock
from uvilar.errors import UvilarError
from uvilar.io import move_into_place


def fake_set(path: Path, marker: str = "old") -> Path:
    path.mkdir(parents=True)
    (path / "manifest.json").write_text(json.dumps({"format": "uvilar-sample-set", "format_version": 2}))
    (path / "marker").write_text(marker)
    return path


def test_only_a_sample_set_is_replaced(tmp_path: Path) -> None:
    assert check_set_output(tmp_path / "new", overwrite=False) == tmp_path / "new"
    s = fake_set(tmp_path / "set")
    assert is_sample_set(s) and check_set_output(s, overwrite=True) == s
    with pytest.raises(UvilarError, match="already exists; pass --overwrite"):
        check_set_output(s, overwrite=False)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "manifest.json").write_text('{"format": "something-else"}')
    with pytest.raises(UvilarError, match="is not a sample set"):
        check_set_output(tmp_path / "other", overwrite=True)
    with pytest.raises(UvilarError, match=r"holds an input of this command .*choose an --out outside"):
        check_set_output(s, overwrite=True, inputs=[s / "img" / "a.png"])
    with pytest.raises(UvilarError, match="holds an input"):
        check_set_output(s, overwrite=True, inputs=[s])
    os.symlink(s, tmp_path / "link")
    with pytest.raises(UvilarError, match="symbolic link"):
        check_set_output(tmp_path / "link", overwrite=True)


def test_replacement_swaps_and_leaves_nothing_beside(tmp_path: Path) -> None:
    out = fake_set(tmp_path / "set", "old")
    staged = fake_set(tmp_path / ".set.tmp", "new")
    move_into_place(staged, out)
    assert (out / "marker").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]


def test_a_second_writer_fails_at_once_and_a_stale_lock_is_taken_over(tmp_path: Path) -> None:
    out = tmp_path / "set"
    lock = tmp_path / ".set.lock"
    with output_lock(out):
        assert json.loads(lock.read_text())["pid"] == os.getpid()
        with output_lock(out):  # re-entrant in the process that holds it
            pass
        assert lock.exists()
    assert not lock.exists()
    # a live owner (another process on this host): refused with the owner and the file to remove
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        lock.write_text(json.dumps({"pid": sleeper.pid, "host": socket.gethostname(), "started": "now"}))
        with pytest.raises(UvilarError, match=rf"being written by another uvilar \(pid {sleeper.pid}.*remove"):
            with output_lock(out):
                pass
    finally:
        sleeper.kill()
        sleeper.wait()
    # the same owner, gone: the lock is stale and taken over
    with output_lock(out):
        assert json.loads(lock.read_text())["pid"] == os.getpid()
    assert not lock.exists()


def test_what_a_killed_writer_left_is_cleared_or_put_back(tmp_path: Path) -> None:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    staged = fake_set(tmp_path / f".set.tmp-{dead.pid}", "half")
    old = fake_set(tmp_path / f".set.old-{dead.pid}", "previous")  # killed between the two renames
    (tmp_path / ".other.tmp-1").mkdir()  # another set's: not ours to touch
    with output_lock(tmp_path / "set"):
        assert not staged.exists() and not old.exists()
        assert (tmp_path / "set" / "marker").read_text() == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.tmp-1", "set"]
