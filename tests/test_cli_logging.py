"""One logging convention: library loggers are named after their modules, and the CLI prints their
records on stderr as ``uvilar: LEVEL: message``, with global -v / -q."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import pytest
from uvilar.cli.main import main

REPO = Path(__file__).resolve().parents[1]


def test_library_loggers_are_named_after_their_modules() -> None:
    for path in [*(REPO / "uvilar").rglob("*.py"), *(REPO / "cli").rglob("*.py")]:
        for name in re.findall(r"getLogger\(([^)]*)\)", path.read_text()):
            assert name in ("__name__", '"uvilar"'), f"{path}: getLogger({name})"


@pytest.mark.parametrize(
    ("flags", "shown"),
    [([], {"warning"}), (["-v"], {"warning", "info"}), (["-vv"], {"warning", "info", "debug"}), (["-q"], set())],
)
def test_the_cli_prefixes_library_records_and_obeys_v_and_q(
    flags: list[str], shown: set[str], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import uvilar.cli.release

    def noisy(args: object) -> int:
        log = logging.getLogger("uvilar.engine.infer")
        log.debug("a debug line")
        log.info("an info line")
        log.warning("a warning line")
        return 0

    monkeypatch.setattr(uvilar.cli.release, "cmd_list", noisy)
    assert main([*flags, "release", "list"]) == 0
    err = capsys.readouterr().err
    for level, text in (("debug", "a debug line"), ("info", "an info line"), ("warning", "a warning line")):
        assert (f"uvilar: {level}: {text}" in err) == (level in shown), (flags, err)
    main(["release", "list"])  # the next command starts from the default again
    assert "uvilar: info:" not in capsys.readouterr().err


def test_an_os_error_on_a_huge_path_is_one_short_line() -> None:
    import errno

    from uvilar.cli.main import os_error_line

    line = os_error_line(OSError(errno.ENOENT, "No such file or directory", "/x" * 30_000))
    assert "\n" not in line and len(line) < 400 and line.endswith("it does not exist; check the path")


def test_sigint_interrupts_a_command_started_as_a_background_job() -> None:
    import signal
    import subprocess
    import sys

    # a script's background job (`uvilar train … &`) starts with SIGINT ignored: the CLI takes it back
    code = (
        "import signal; from uvilar.cli.main import interrupt_on_sigint; "
        "assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN; interrupt_on_sigint(); "
        "print(signal.getsignal(signal.SIGINT) is signal.default_int_handler)"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    assert r.returncode == 0 and r.stdout.strip() == "True", r.stderr
