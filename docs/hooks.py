"""MkDocs hooks (``hooks:`` in mkdocs.yml): the pages that are generated, so that they cannot drift.

* ``reference/cli.md`` — every ``uvilar`` command's ``--help``, rendered from the argparse parser
  that the CLI itself builds (``uvilar.cli.main.build_parser``), at build time.
* ``results/**`` — the benchmark results under ``benchmarks/results/`` (their Markdown tables and
  PNG figures), served from where they are in the repository rather than copied into ``docs/``.
* ``<!-- uvilar-exports -->`` in a page — replaced by the table of the names ``import uvilar``
  exports (``uvilar._EXPORTS``) and the module each comes from.

Nothing is written into ``docs/``: the generated files exist only in the build.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path
from typing import Any

from mkdocs.config.defaults import MkDocsConfig
from mkdocs.structure.files import File, Files
from mkdocs.structure.pages import Page

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
CLI_PAGE = "reference/cli.md"
EXPORTS_MARKER = "<!-- uvilar-exports -->"
HELP_WIDTH = 100  # argparse wraps --help to the terminal; fix it so that the page is the same everywhere


def _parser() -> argparse.ArgumentParser:
    """The CLI's own parser (``uvilar.cli.main``: the repository's ``cli/`` folder, installed inside the package)."""
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    for name in ("uvilar.cli.main",):
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name is not None and name.startswith(e.name):
                continue
            raise
        parser: argparse.ArgumentParser = module.build_parser()
        return parser
    raise RuntimeError("uvilar.cli.main cannot be imported: install uvilar (pip install -e .)")


def _commands(
    parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
) -> list[tuple[tuple[str, ...], str, argparse.ArgumentParser]]:
    """(command words, one-line help, parser) for ``parser`` and every subcommand below it, in order."""
    found: list[tuple[tuple[str, ...], str, argparse.ArgumentParser]] = (
        [(path, parser.description or "", parser)] if not path else []
    )
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help or "" for a in action._choices_actions}
            for name, sub in action.choices.items():
                if sub in [p for _, _, p in found]:  # an alias
                    continue
                found.append(((*path, name), str(helps.get(name, "")), sub))
                found.extend(_commands(sub, (*path, name)))
    return found


def _anchor(words: tuple[str, ...]) -> str:
    return "uvilar-" + "-".join(words) if words else "uvilar"


def render_cli() -> str:
    """The CLI reference page: a table of every command, then each command's ``--help``."""
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(HELP_WIDTH)
    try:
        parser = _parser()
        commands = _commands(parser)
        lines = [
            "# Command-line reference",
            "",
            "Generated at build time from the parser that `uvilar` itself builds (`build_parser()` in the CLI's",
            "`main` module), so it is the `--help` of the installed code, option for option. Every command also",
            "takes `--debug` (the traceback of an error; also `UVILAR_DEBUG=1`). Exit status: 0 ok, 1 failure,",
            "2 bad usage, 130 interrupted, 141 stdout closed.",
            "",
            "| command | what it does |",
            "|---|---|",
        ]
        for words, help_text, _ in commands:
            title = " ".join(("uvilar", *words))
            lines.append(f"| [`{title}`](#{_anchor(words)}) | {help_text.replace('|', '&#124;')} |")
        lines.append("")
        for words, _, sub in commands:
            title = " ".join(("uvilar", *words))
            level = "#" * min(2 + max(len(words) - 1, 0), 4)
            lines += [f"{level} `{title}` {{#{_anchor(words)}}}", "", "```text", sub.format_help().rstrip(), "```", ""]
        return "\n".join(lines)
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old


def render_exports() -> str:
    """A Markdown table of ``import uvilar``'s lazy exports and their modules."""
    import uvilar

    exports: dict[str, str] = dict(uvilar._EXPORTS)
    rows = ["| `uvilar.` name | defined in |", "|---|---|"]
    for name, module in exports.items():
        rows.append(f"| `{name}` | `{module}` |")
    return "\n".join(rows)


def on_files(files: Files, config: MkDocsConfig, **kwargs: Any) -> Files:
    files.append(File.generated(config, CLI_PAGE, content=render_cli()))
    for path in sorted(RESULTS.rglob("*")):
        if path.suffix in (".md", ".png") and path.is_file():
            uri = "results/" + path.relative_to(RESULTS).as_posix()
            files.append(File.generated(config, uri, abs_src_path=str(path)))
    return files


def on_page_markdown(markdown: str, page: Page, config: MkDocsConfig, files: Files, **kwargs: Any) -> str:
    if EXPORTS_MARKER in markdown:
        markdown = markdown.replace(EXPORTS_MARKER, render_exports())
    return markdown
