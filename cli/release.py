"""`uvilar release`: the weights that ship with uvilar (list, verify, pack a training run into one)."""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path
from typing import Any

from uvilar.system import usable_cpus


def cmd_list(args: argparse.Namespace) -> int:
    from uvilar.release import PREFIX, read_index

    releases = read_index(args.root)
    if not releases:
        print(f"no released models in {args.root}")
        return 0
    for r in releases.values():
        h = r.entry.get("heldout", {}).get("figures", {})
        figs = (
            f"held-out lat {h['lateral_m_mae']:.2f} m, lon {h['longitudinal_m_mae']:.2f} m, "
            f"ori {h['orientation_deg_mae']:.2f}°"
            if h
            else ""
        )
        print(
            f"{PREFIX}{r.name:<16} {r.model_name:<18} {r.bytes / 1e6:6.1f} MB  "
            f"{r.entry['recipe']['steps']} steps  {figs}  card: {r.card}"
        )
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from uvilar.errors import UvilarError
    from uvilar.release import read_index, verify

    releases = read_index(args.root)
    names = args.names or list(releases)
    unknown = [n for n in names if n not in releases]
    if unknown:
        raise UvilarError(f"no released model {unknown[0]!r}; the released ones: {', '.join(releases) or 'none'}")
    for n in names:
        print(f"{n}: {verify(releases[n])} matches sha256 {releases[n].sha256[:16]}…")
    return 0


def cmd_pack(args: argparse.Namespace) -> int:
    from uvilar.release import pack

    machine = args.machine or f"{platform.machine()} CPU, {usable_cpus()} cores"
    r = pack(
        args.run,
        args.name,
        root=args.root,
        release_name=args.release,
        summary=args.summary,
        data_text=args.data_text,
        config=args.config,
        command=args.command,
        machine=machine,
        heldout_set=args.heldout_set,
        heldout_what=args.heldout_what,
        data_root=args.data_root,
        work=args.work,
        recipe_note=args.recipe_note,
    )
    print(
        json.dumps(
            {
                "name": r.name,
                "file": str(r.path),
                "sha256": r.sha256,
                "bytes": r.bytes,
                "heldout": r.entry["heldout"]["figures"],
            },
            indent=1,
        )
    )
    return 0


def register(sub: Any) -> None:
    from uvilar.release import WEIGHTS_DIR

    p = sub.add_parser(
        "release",
        help="the released weights: list, verify, or pack a training run into one",
        description="Released weights ship inside uvilar (uvilar/weights/): use one with "
        "--checkpoint release:NAME; its sha256 is checked before it is read.",
    )
    rsub = p.add_subparsers(dest="release_cmd", required=True)
    ls = rsub.add_parser("list", help="the released models with their held-out figures")
    ls.add_argument("--root", type=Path, default=WEIGHTS_DIR, help=argparse.SUPPRESS)
    ls.set_defaults(func=cmd_list)
    v = rsub.add_parser("verify", help="check released files against their checksums")
    v.add_argument("names", nargs="*", help="models to check (default: all)")
    v.add_argument("--root", type=Path, default=WEIGHTS_DIR, help=argparse.SUPPRESS)
    v.set_defaults(func=cmd_verify)
    k = rsub.add_parser("pack", help="release a training run's last checkpoint (scripts/train_release.sh)")
    k.add_argument("--run", required=True, type=Path, help="training run folder (RUN/checkpoints/last.pt)")
    k.add_argument("--name", required=True, help="released model name (release:NAME)")
    k.add_argument("--root", type=Path, default=WEIGHTS_DIR, help="release folder (default: uvilar/weights)")
    k.add_argument("--release", required=True, help="release name, e.g. demo-2026.12")
    k.add_argument("--summary", required=True, help="one line for the card: what the model is for")
    k.add_argument("--data-text", required=True, help="the card's training-data paragraph")
    k.add_argument("--config", required=True, help="the run config the model was trained with")
    k.add_argument("--command", required=True, help="the training command, for the card")
    k.add_argument("--machine", help="where it was trained (default: this machine)")
    k.add_argument("--recipe-note", default="", help="a line for the card's recipe (e.g. how this run differed)")
    k.add_argument("--heldout-set", required=True, type=Path, help="sample set whose test split the card scores")
    k.add_argument("--heldout-what", required=True, help="the card's sentence on the held-out frames")
    k.add_argument("--data-root", required=True, type=Path, help="folder holding osm/ (the check subset's map)")
    k.add_argument("--work", required=True, type=Path, help="scratch folder for predictions and the check subset")
    k.set_defaults(func=cmd_pack)
