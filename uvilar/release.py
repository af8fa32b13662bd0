"""Released weights: checkpoints that ship with uvilar, verified before they are used.

A release is a folder of model-only checkpoints (``uvilar-checkpoint/1`` files without the
optimizer state) with one index and a model card per model::

    uvilar/weights/index.json        {"format": "uvilar-release/1", "release": NAME, "models": {
                                       MODEL: {"file", "sha256", "bytes", "model_name", "card",
                                               "recipe": {...}, "heldout": {...}, "check": {...}}}}
    uvilar/weights/MODEL.pt          the weights (fp32), loadable by every ``--checkpoint``
    uvilar/weights/MODEL.md          the model card: data, recipe, commit, held-out figures, licences

``--checkpoint release:MODEL`` (:func:`resolve_checkpoint`) names a released model; its file is
checked against the sha256 in the index before it is read, so a damaged or swapped file is refused
with one line. The weights are in the package: using them needs no network.

``scripts/train_release.sh`` is the recipe that made them (its budget is in each card);
:func:`pack` turns a finished training run into a release entry, and :func:`check_set` makes the
small fixed held-out subset on which each card records its figures and on which
``tests/test_release.py`` reproduces them.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from uvilar.errors import UvilarError
from uvilar.io import file_sha256, parse_json, read_input_text, short, write_text_atomic

FORMAT = "uvilar-release/1"
WEIGHTS_DIR = Path(__file__).with_name("weights")
PREFIX = "release:"
# what a released checkpoint keeps of a training checkpoint (no optimizer, scheduler, RNG state)
KEEP_KEYS = ("model_name", "model_config", "train_config", "data_config", "class_names", "step", "epoch")
# the card's figures are reproduced within this much (MAE: metres or degrees; recalls: points of %)
CHECK_TOLERANCE = {"mae": 0.02, "recall": 7.0}
# the fixed held-out subset of the check: a box of the Bayreuth extract (a city no release trains on)
CHECK_SUBSET: dict[str, Any] = {
    "osm": "osm/north-bayreuth.osm.gz",
    "bbox": "11.530,50.000,11.556,50.018",
    "resolution_m": 0.25,
    "drives": 2,
    "frames_per_drive": 8,
    "fps": 1.0,
    "noise": "fine",
    "crop_size_m": 80.0,
    "seed": 7,
    "rig": "kitti",
}


@dataclass(frozen=True)
class Release:
    """One released model: its file, checksum and card (an entry of ``index.json``)."""

    name: str
    path: Path
    sha256: str
    bytes: int
    model_name: str
    card: Path
    entry: Mapping[str, Any]


def read_index(root: str | Path = WEIGHTS_DIR) -> dict[str, Release]:
    """The released models of the release folder ``root`` by name (empty when it holds no index). The
    index is read as any input: a regular file of a bounded size, JSON of a bounded nesting."""
    root = Path(root)
    path = root / "index.json"
    if not path.exists() and not path.is_symlink():
        return {}
    fix = "reinstall uvilar (or `git checkout uvilar/weights` in a clone)"
    try:
        index = parse_json(read_input_text(path, "json", "release index"), f"the release index {path}", fix)
    except OSError as e:
        raise UvilarError(f"the release index {path} does not read ({short(e)}); {fix}") from None
    try:
        if index.get("format") != FORMAT:
            raise ValueError(index.get("format"))
        return {
            str(name): Release(
                str(name),
                root / e["file"],
                str(e["sha256"]),
                int(e["bytes"]),
                str(e["model_name"]),
                root / e["card"],
                e,
            )
            for name, e in index["models"].items()
        }
    except (AttributeError, KeyError, TypeError, ValueError):
        raise UvilarError(f"{path} is not a {FORMAT} index; {fix}") from None


def verify(release: Release) -> Path:
    """The release's file, after checking its size and sha256 against the index (UvilarError if not)."""
    fix = "reinstall uvilar (or `git checkout uvilar/weights` in a clone) to get the released file back"
    if not release.path.is_file():
        raise UvilarError(f"released model {release.name!r}: {release.path} is missing; {fix}")
    size = release.path.stat().st_size
    if size != release.bytes or file_sha256(release.path) != release.sha256:
        raise UvilarError(
            f"released model {release.name!r}: {release.path} does not match the checksum of its "
            f"release (sha256 {release.sha256[:12]}…, {release.bytes} bytes; the file has {size}); {fix}"
        )
    return release.path


def resolve_checkpoint(spec: str | Path, root: str | Path = WEIGHTS_DIR) -> Path:
    """A ``--checkpoint`` value as a path: ``release:NAME`` → the verified released file; any
    other value unchanged."""
    text = str(spec)
    if not text.startswith(PREFIX):
        return Path(spec)
    name = text[len(PREFIX) :]
    releases = read_index(root)
    if name not in releases:
        known = ", ".join(f"{PREFIX}{n}" for n in releases) or "none in this installation"
        raise UvilarError(f"no released model {name!r}; the released ones: {known} (`uvilar release list`)")
    return verify(releases[name])


def git_commit(repo: Path) -> str | None:
    """The commit of ``repo``'s HEAD (with ``+dirty`` if its tracked files differ), or None."""
    try:
        head = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = (
            subprocess.run(
                ["git", "-C", str(repo), "diff", "--quiet", "HEAD", "--", "uvilar", "cli", "configs"],
                capture_output=True,
            ).returncode
            != 0
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("+dirty" if dirty else "")


def strip_checkpoint(src: str | Path, dst: str | Path, release: Mapping[str, Any]) -> int:
    """Write the model-only checkpoint of the training checkpoint ``src`` to ``dst`` (with a
    ``release`` record); returns its size in bytes. The weights are the file's, unchanged."""
    from uvilar.engine.checkpoint import load_checkpoint, save_checkpoint

    ckpt = load_checkpoint(src)
    payload = {k: ckpt[k] for k in KEEP_KEYS if k in ckpt}
    payload["state_dict"] = {k: v.detach().clone().contiguous() for k, v in ckpt["state_dict"].items()}
    payload["release"] = dict(release)
    save_checkpoint(dst, payload)
    return Path(dst).stat().st_size


def _uvilar(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "uvilar", *args], check=True, stdout=subprocess.DEVNULL)


def check_set(data_root: str | Path, work: str | Path) -> Path:
    """The fixed held-out subset of :data:`CHECK_SUBSET` under ``work`` (a store and a sample set,
    made once and reused); returns the sample set's path. ``data_root``: the folder holding ``osm/``."""
    c = CHECK_SUBSET
    work = Path(work)
    store, out = work / "check.zarr", work / "check-set"
    src = Path(data_root) / c["osm"]
    if not src.is_file():
        raise UvilarError(f"the check subset needs {src}; pass the data folder that holds {c['osm']}")
    if not (out / "manifest.json").is_file():
        _uvilar(
            "maps",
            "build",
            str(src),
            "--out",
            str(store),
            "--bbox",
            c["bbox"],
            "--resolution",
            str(c["resolution_m"]),
            "--workers",
            "1",
            "-q",
        )
        _uvilar(
            "datasets",
            "simulate",
            "--store",
            str(store),
            "--out",
            str(out),
            "--drives",
            str(c["drives"]),
            "--frames-per-drive",
            str(c["frames_per_drive"]),
            "--fps",
            str(c["fps"]),
            "--noise",
            c["noise"],
            "--crop-size-m",
            str(c["crop_size_m"]),
            "--rig",
            c["rig"],
            "--split-fractions",
            "test=1",
            "--seed",
            str(c["seed"]),
            "--workers",
            "1",
            "--quiet",
        )
    return out


FIGURE_KEYS = (
    "lateral_m_mae",
    "longitudinal_m_mae",
    "orientation_deg_mae",
    "lateral_recall@1m",
    "longitudinal_recall@1m",
    "orientation_recall@1deg",
    "position_recall@1m",
    "num_frames",
)


def _keep(summary: Mapping[str, Any]) -> dict[str, float]:
    return {k: float(summary[k]) for k in FIGURE_KEYS if k in summary}


def figures_on(
    checkpoint: str | Path, set_dir: str | Path, out: str | Path, split: str = "test"
) -> tuple[dict[str, float], dict[str, float]]:
    """The card's figures of ``checkpoint`` on a split, and the prior's on the same frames: infer into
    ``out``, evaluate, keep :data:`FIGURE_KEYS`."""
    from uvilar.engine.evaluate import evaluate_predictions, has_ground_truth
    from uvilar.engine.infer import read_predictions, run_infer
    from uvilar.metrics import pose_errors, summarize

    pred = run_infer(checkpoint, str(set_dir), split, out, force=True, quiet=True)
    summary = evaluate_predictions(pred, plot=False)
    rows = [r for r in read_predictions(pred)[1] if has_ground_truth(r)]
    prior = summarize(pose_errors([r["prior_pose"] for r in rows], [r["gt_pose_world"] for r in rows]))
    return _keep(summary), _keep(prior)


def compare_figures(card: Mapping[str, float], now: Mapping[str, float]) -> list[str]:
    """The figures of ``now`` that are further from the card's than :data:`CHECK_TOLERANCE` (text lines)."""
    bad = []
    for k, want in card.items():
        if k == "num_frames":
            if int(now.get(k, -1)) != int(want):
                bad.append(f"{k}: {now.get(k)} frames, card {int(want)}")
            continue
        tol = CHECK_TOLERANCE["mae" if k.endswith("_mae") else "recall"]
        got = now.get(k)
        if got is None or abs(got - want) > tol:
            bad.append(f"{k}: {got} vs the card's {want} (tolerance {tol})")
    return bad


def _table(figures: Mapping[str, Mapping[str, float]]) -> list[str]:
    labels = {
        "lateral_m_mae": "lateral MAE (m)",
        "longitudinal_m_mae": "longitudinal MAE (m)",
        "orientation_deg_mae": "orientation MAE (°)",
        "lateral_recall@1m": "lateral R@1 m (%)",
        "longitudinal_recall@1m": "longitudinal R@1 m (%)",
        "orientation_recall@1deg": "orientation R@1° (%)",
        "position_recall@1m": "position R@1 m (%)",
        "num_frames": "frames",
    }
    names = list(figures)
    lines = ["| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for k, label in labels.items():
        cells = [
            f"{figures[n][k]:.0f}" if k == "num_frames" else f"{figures[n][k]:.3g}" if k in figures[n] else "–"
            for n in names
        ]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def model_card(name: str, entry: Mapping[str, Any]) -> str:
    """The Markdown model card of a release entry."""
    r = entry["recipe"]
    lines = [
        f"# `release:{name}` — {entry['model_name']}",
        "",
        f"{entry.get('summary', '')}",
        "",
        "## Use",
        "",
        "```bash",
        f"uvilar evaluate --checkpoint release:{name} --data SET --split test --out PRED",
        f"uvilar track --checkpoint release:{name} --data SET --split test --out TRACK",
        "```",
        "",
        "The file is checked against the sha256 of `index.json` before it is read.",
        "",
        "## Data",
        "",
        r["data"],
        "",
        "## Recipe",
        "",
        f"- config: `{r['config']}` (model `{entry['model_name']}`)",
        f"- {r['steps']} training steps, batch {r['batch_size']}, seed {r['seed']}, no validation "
        f"(the weights are the last step's)",
        f"- command: `{r['command']}`",
        f"- training time: {r['train_s']:.0f} s on {r['machine']}",
        f"- uvilar commit: `{r['commit']}`",
        *([f"- {r['note']}"] if r.get("note") else []),
        "",
        "## Held-out figures",
        "",
        entry["heldout"]["what"],
        "",
        *_table({"this model": entry["heldout"]["figures"], "prior (input)": entry["heldout"]["prior"]}),
        "",
        "## Check subset",
        "",
        f"`tests/test_release.py` reproduces these on a fixed subset ({entry['check']['what']}) within "
        f"{CHECK_TOLERANCE['mae']} m / ° on every MAE and {CHECK_TOLERANCE['recall']} points on every recall:",
        "",
        *_table({"this model": entry["check"]["figures"]}),
        "",
        "## Licences",
        "",
        "The weights were trained on images rendered from OpenStreetMap data (© OpenStreetMap contributors, "
        "ODbL 1.0); the map data they were trained on is ODbL, the weights are released under the project's "
        "licence (see LICENSE). The KITTI camera calibration used by the rig is CC BY-NC-SA 3.0.",
        "",
    ]
    return "\n".join(lines)


def add_to_index(root: str | Path, release_name: str, name: str, entry: Mapping[str, Any]) -> None:
    """Add (or replace) model ``name`` in ``root/index.json`` and write its card beside it."""
    root = Path(root)
    path = root / "index.json"
    index: dict[str, Any] = (
        json.loads(path.read_text()) if path.is_file() else {"format": FORMAT, "release": release_name, "models": {}}
    )
    index["release"] = release_name
    index["models"][name] = dict(entry)
    write_text_atomic(root / entry["card"], model_card(name, entry))
    write_text_atomic(path, json.dumps(index, indent=1) + "\n")


def pack(
    run: str | Path,
    name: str,
    *,
    root: str | Path = WEIGHTS_DIR,
    release_name: str,
    summary: str,
    data_text: str,
    config: str,
    command: str,
    machine: str,
    heldout_set: str | Path,
    heldout_what: str,
    data_root: str | Path,
    work: str | Path,
    recipe_note: str = "",
) -> Release:
    """Release the last checkpoint of the training run ``run`` as model ``name`` of ``root``: the
    model-only file, its held-out figures (``heldout_set``'s test split) and the check subset's
    figures (:func:`check_set`), the card and the index entry."""
    from uvilar.engine.checkpoint import load_checkpoint

    run, root, work = Path(run), Path(root), Path(work)
    src = run / "checkpoints" / "last.pt"
    ckpt = load_checkpoint(src)
    log = run / "log.jsonl"
    train_s = 0.0
    if log.is_file():
        for line in log.read_text().splitlines():
            row = json.loads(line)
            if row.get("kind") == "step":
                train_s += float(row.get("time_s", 0.0))
    tc = ckpt.get("train_config") or {}
    recipe = {
        "config": config,
        "steps": int(ckpt["step"]),
        "batch_size": tc.get("batch_size"),
        "seed": tc.get("seed", 0),
        "command": command,
        "train_s": train_s,
        "machine": machine,
        "commit": git_commit(Path(__file__).resolve().parents[1]) or "unknown",
        "data": data_text,
        "note": recipe_note,
    }
    root.mkdir(parents=True, exist_ok=True)
    dst = root / f"{name}.pt"
    strip_checkpoint(src, dst, {"name": name, "release": release_name, "recipe": recipe})
    heldout, prior = figures_on(dst, heldout_set, work / f"heldout-{name}")
    check, _ = figures_on(dst, check_set(data_root, work), work / f"check-{name}")
    c = CHECK_SUBSET
    entry = {
        "file": dst.name,
        "sha256": file_sha256(dst),
        "bytes": dst.stat().st_size,
        "model_name": ckpt["model_name"],
        "card": f"{name}.md",
        "summary": summary,
        "recipe": recipe,
        "heldout": {"what": heldout_what, "figures": heldout, "prior": prior},
        "check": {
            "what": f"{c['drives']} drives × {c['frames_per_drive']} frames simulated over the box "
            f"{c['bbox']} of `{c['osm']}`, seed {c['seed']}, noise `{c['noise']}`",
            "figures": check,
        },
    }
    add_to_index(root, release_name, name, entry)
    return read_index(root)[name]
