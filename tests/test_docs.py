"""The README and the docs: the README's Python runs as written, its links lead somewhere, its command
table names every command, and the docs site builds with warnings as errors."""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from uvilar.cli.main import build_parser

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
INDEX = REPO / "uvilar" / "weights" / "index.json"


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, re.S | re.M)


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """The command words of every leaf command of ``parser`` (``("maps", "build")``, ``("train",)``, …)."""
    found: list[tuple[str, ...]] = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                below = _commands(sub, (*path, name))
                found.extend(below or [(*path, name)])
    return found


def test_the_readme_keeps_the_two_commands_and_the_data_licences() -> None:
    text = README.read_text()
    # .ci/run and the task runner read these two lines; the licences are checked in test_packaging too
    assert re.search(r"^bash scripts/demo\.sh +# main job: ", text, re.M)
    assert re.search(r"^bash scripts/test\.sh +# tests: ", text, re.M)
    assert "## Data and licences" in text and "CITATION.cff" in text


def test_the_readme_has_one_python_snippet_of_ten_lines_and_the_docs_show_the_same() -> None:
    (snippet,) = _python_blocks(README.read_text())
    assert len([line for line in snippet.splitlines() if line.strip()]) <= 10, snippet
    assert snippet in _python_blocks((REPO / "docs" / "getting-started.md").read_text())


def test_every_link_of_the_readme_and_its_picture_exist() -> None:
    text = README.read_text()
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    local = [link for link in links if "://" not in link]
    assert any(link.startswith("docs/") for link in local)
    for link in local:
        assert (REPO / link).exists(), link
    (picture,) = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert (REPO / picture).suffix == ".png" and (REPO / picture).stat().st_size < 300_000


def test_the_readme_command_table_names_every_command_of_the_parser() -> None:
    table = "\n".join(line for line in README.read_text().splitlines() if line.startswith("| `uvilar "))
    for words in _commands(build_parser()):
        # `uvilar maps build | info | render`: the group's first word and each subcommand on the group's line
        group = [line for line in table.splitlines() if line.startswith(f"| `uvilar {words[0]}")]
        assert group, f"the README's command table has no line for `uvilar {words[0]}`"
        if len(words) > 1:
            assert any(re.search(rf"[ `|]{re.escape(words[-1])}[ `]", line) for line in group), " ".join(words)


def _documented_commands() -> list[tuple[str, str]]:
    """(page, command line) of every ``uvilar …`` line in the bash blocks of the docs and the README,
    continuation lines joined, comments dropped; lines with placeholders (``[--opt X]``, ``...``) left out."""
    found = []
    for page in [README, *sorted((REPO / "docs").rglob("*.md"))]:
        for block in re.findall(r"^```bash\n(.*?)^```", page.read_text(), re.S | re.M):
            for line in re.sub(r"\\\n\s*", " ", block).splitlines():
                line = re.split(r"\s#\s", line)[0].strip()
                if line.startswith("uvilar ") and "[" not in line and "..." not in line:
                    found.append((str(page.relative_to(REPO)), line))
    return found


def test_every_documented_command_line_parses() -> None:
    import contextlib
    import io
    import shlex

    from uvilar.cli.main import join_negative_values

    parser = build_parser()
    lines = _documented_commands()
    assert len(lines) > 40  # the walkthroughs and the guide
    for page, line in lines:
        argv = join_negative_values(parser, shlex.split(line)[1:])
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err):
                parser.parse_args(argv)
        except SystemExit:
            pytest.fail(f"{page}: `{line}` does not parse: {err.getvalue().strip().splitlines()[-1]}")


@pytest.mark.slow
@pytest.mark.usefixtures("one_torch_thread")
def test_the_readme_snippet_runs_as_written(
    data_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    if not INDEX.is_file():
        pytest.skip(f"no released weights yet ({INDEX.relative_to(REPO)} is missing): scripts/train_release.sh")
    from uvilar.maps.build import build_store
    from uvilar.maps.osm.reader import OsmSource
    from uvilar.sim.simulate import SimulateConfig, simulate
    from uvilar.sim.world import WorldConfig

    # what the demo leaves in out/, small: a real OSM store (the default taxonomy the release was trained
    # on) and drives simulated over it with the release's `fine` priors and 80 m crops
    out = tmp_path / "out"
    store = out / "monaco.zarr"
    build_store(OsmSource(data_dir / "osm" / "berlin-siegessaeule.osm.gz"), store, quiet=True)
    cfg = SimulateConfig(
        drives=2,
        frames_per_drive=2,
        noise="fine",
        crop_size_m=80.0,
        image_scale=0.12,
        split_fractions={"train": 1, "test": 1},
        world=WorldConfig(margin_m=40.0),
    )
    simulate(store, out / "sim-monaco", cfg, quiet=True)

    (snippet,) = _python_blocks(README.read_text())
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, object] = {"__name__": "__readme__"}
    exec(compile(snippet, "README.md", "exec"), namespace)

    rows = namespace["rows"]
    assert isinstance(rows, list) and len(rows) == 2  # the test drive's frames
    for row in rows:
        assert len(row["pose_world"]) == 3 and all(math.isfinite(v) for v in row["pose_world"])
        assert len(row["sigma"]) == 3 and all(v > 0 for v in row["sigma"])
    crop = namespace["crop"]
    assert crop.shape == (len(namespace["store"].class_names), 80, 80)  # type: ignore[attr-defined]
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith(rows[0]["frame_id"]) and printed[1].endswith("covers most of the map around it")


@pytest.mark.slow
def test_the_docs_build_with_warnings_as_errors(tmp_path: Path) -> None:
    for module in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers"):
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{module} is not installed (pip install -e '.[docs]')")
    site = tmp_path / "site"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mkdocs",
            "build",
            "--strict",
            "--config-file",
            str(REPO / "mkdocs.yml"),
            "--site-dir",
            str(site),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=REPO,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    # the generated pages: every command's --help, the API from the docstrings, the benchmark figures
    cli = (site / "reference" / "cli" / "index.html").read_text()
    for words in _commands(build_parser()):
        assert f"uvilar {' '.join(words)}" in cli, words
    assert "--max-pixels" in cli and "--split-fractions" in cli
    api = (site / "reference" / "api" / "index.html").read_text()
    assert "load_model" in api and "open_dataset" in api and "uvilar.maps.store" in api
    assert (site / "results" / "accuracy" / "curves-fine.png").is_file()
    assert (site / "results" / "accuracy" / "heading-experiments" / "index.html").is_file()
    assert not list((REPO / "docs").rglob("cli.md")), "the CLI reference is generated, never committed"
