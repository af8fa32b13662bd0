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
def test_a_finished_folder_replaces_the_old_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, exchange: bool
) -> None:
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


# --- inputs: regular files of a bounded size, JSON of a bounded depth -----------------------------------


@pytest.mark.parametrize("kind", ["fifo", "folder", "device"])
def test_an_input_that_is_not_a_regular_file_is_refused_without_blocking(tmp_path: Path, kind: str) -> None:
    from uvilar.errors import UvilarError

    path = tmp_path / "in.json"
    if kind == "fifo":
        os.mkfifo(path)  # no writer: a blocking open would wait for ever
    elif kind == "folder":
        path.mkdir()
    else:
        path = Path("/dev/zero")
    with pytest.raises(UvilarError, match=r"not a regular file|is a folder"):
        io.read_input_bytes(path, "json", "manifest")


def test_an_input_larger_than_its_kind_allows_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from uvilar.errors import UvilarError

    monkeypatch.setitem(io.MAX_BYTES, "json", 1000)
    path = tmp_path / "big.json"
    path.write_bytes(b" " * 1001)
    with pytest.raises(UvilarError, match="is 1001 bytes, more than the 1000 bytes a json file may have"):
        io.read_input_bytes(path, "json", "manifest")
    path.write_bytes(b" " * 1000)
    assert len(io.read_input_bytes(path, "json", "manifest")) == 1000


def test_json_nesting_is_bounded() -> None:
    from uvilar.errors import UvilarError

    assert io.parse_json("[" * 64 + "]" * 64, "x") == eval("[" * 64 + "]" * 64)
    for depth in (65, 100_000):
        with pytest.raises(UvilarError, match="nests deeper than 64 levels"):
            io.parse_json("[" * depth + "]" * depth, "x")


def test_images_are_read_and_written_under_any_bytes(tmp_path: Path) -> None:
    import numpy as np

    path = Path(os.fsdecode(os.fsencode(tmp_path) + b"/caf\xe9-\xff.png"))  # not UTF-8
    img = np.arange(5 * 7 * 3, dtype=np.uint8).reshape(5, 7, 3)
    io.write_image(path, img)
    back = io.read_image(path)
    assert back is not None and np.array_equal(back, img)
    path.write_bytes(b"not an image")
    assert io.read_image(path) is None


def test_short_never_walks_a_shared_value_whole() -> None:
    shared: list[object] = ["x"]
    for _ in range(40):
        shared = [shared, shared]
    assert len(io.short(shared)) <= io.MESSAGE_VALUE_CHARS
    assert io.short("a\nb" + "c" * 1000).startswith("a b") and len(io.short("c" * 1000)) == io.MESSAGE_VALUE_CHARS


def test_an_atomic_write_fsyncs_the_file_before_the_rename_and_the_folder_after(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os

    import uvilar.io

    events: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        events.append("fsync " + os.readlink(f"/proc/self/fd/{fd}"))
        real_fsync(fd)

    def replace(a: str | Path, b: str | Path) -> None:
        events.append(f"replace {Path(b).name}")
        real_replace(a, b)

    monkeypatch.setattr(uvilar.io.os, "fsync", fsync)
    monkeypatch.setattr(uvilar.io.os, "replace", replace)
    uvilar.io.write_text_atomic(tmp_path / "a.json", "{}")
    assert events == [f"fsync {tmp_path / '.a.json.tmp'}", "replace a.json", f"fsync {tmp_path}"]


def test_a_staged_folder_is_fsynced_before_it_takes_its_name_and_its_folder_after(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    events: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        events.append("fsync " + os.readlink(f"/proc/self/fd/{fd}"))
        real_fsync(fd)

    def replace(a: str | Path, b: str | Path) -> None:
        events.append(f"replace {Path(b).name}")
        real_replace(a, b)

    staged = tmp_path / ".out.tmp"
    (staged / "sub").mkdir(parents=True)
    (staged / "sub" / "x").write_text("1")
    (staged / "y").write_text("2")
    monkeypatch.setattr(io.os, "fsync", fsync)
    monkeypatch.setattr(io.os, "replace", replace)
    io.sync_tree(staged)
    io.move_into_place(staged, tmp_path / "out")
    synced = set(events[:-2])
    assert synced == {f"fsync {p}" for p in (staged / "sub" / "x", staged / "sub", staged / "y", staged)}
    assert events[-2:] == ["replace out", f"fsync {tmp_path}"]
    io.write_json_atomic(tmp_path / "v.json", {"a": [1, 2]})
    assert (tmp_path / "v.json").read_text() == '{\n "a": [\n  1,\n  2\n ]\n}\n'
