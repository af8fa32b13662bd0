"""The shared atomic writes: a reader sees the old file or folder or the new one, never half of one."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest

import uvilar.io as io
from uvilar.io import atomic_file, file_sha256, move_into_place, temporary_name, write_text_atomic


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    out = write_text_atomic(tmp_path / "sub" / "a.json", "old")  # missing folders are made
    with pytest.raises(RuntimeError), atomic_file(out) as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert out.read_text() == "old"
    assert sorted(p.name for p in out.parent.iterdir()) == ["a.json"]
    write_text_atomic(out, "new")
    assert out.read_text() == "new" and not temporary_name(out).exists()


def _folder(path: Path, text: str) -> Path:
    path.mkdir()
    (path / "f.txt").write_text(text)
    return path


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "rename-away"])
def test_a_finished_folder_replaces_the_old_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                exchange: bool) -> None:
    if not exchange:  # kernels or file systems without RENAME_EXCHANGE
        monkeypatch.setattr(io, "_exchange", lambda a, b: False)
    out = _folder(tmp_path / "set", "old")
    move_into_place(_folder(tmp_path / ".set.partial", "new"), out)
    assert (out / "f.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]  # neither the staged nor the old folder is left


def test_a_failed_move_puts_the_old_folder_back(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(io, "_exchange", lambda a, b: False)
    out = _folder(tmp_path / "set", "old")
    staged = _folder(tmp_path / ".set.partial", "new")
    real = os.replace

    def replace(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
        if Path(src) == staged:
            raise OSError(28, "No space left on device")
        real(src, dst)

    monkeypatch.setattr(io.os, "replace", replace)
    with pytest.raises(OSError, match="No space left"):
        move_into_place(staged, out)
    assert (out / "f.txt").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".set.partial", "set"]


def test_file_sha256_is_the_digest_of_the_bytes(tmp_path: Path) -> None:
    data = os.urandom(3 * 1024 * 1024 + 17)  # more than one read chunk
    (tmp_path / "x.bin").write_bytes(data)
    assert file_sha256(tmp_path / "x.bin") == hashlib.sha256(data).hexdigest()
