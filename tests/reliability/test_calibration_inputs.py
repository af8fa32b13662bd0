"""A σ calibration file is a shared input too (`--calibration FILE` of infer, evaluate, track): broken,
foreign, missing or special files are one-line errors naming the file and the fix, never an internal error."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import pytest

from uvilar.calibration import read_calibration
from uvilar.errors import UvilarError

CASES: dict[str, tuple[Callable[[Path], None], str]] = {
    "not JSON": (lambda p: p.write_text("{nope"), "not valid JSON"),
    "another format": (lambda p: p.write_text(json.dumps({"format": "x"})), "not a σ calibration"),
    "a list": (lambda p: p.write_text("[1, 2]"), "not a σ calibration"),
    "a FIFO": (lambda p: os.mkfifo(p), "FIFO"),
    "missing": (lambda p: None, "does not exist"),
    "a folder": (lambda p: p.mkdir(), "not a regular file"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_bad_calibration_file_is_one_line_naming_it(case: str, tmp_path: Path) -> None:
    make, message = CASES[case]
    path = tmp_path / "c.calibration.json"
    make(path)
    with pytest.raises(UvilarError, match=message) as err:
        read_calibration(path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)
