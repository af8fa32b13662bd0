"""Checkpoints written before must still load: the models' parameter names and shapes are frozen.

``state_keys.json`` lists every state-dict entry (name → shape) of a tiny U-ViLAR with every part
switched on (and the vote confidence) and of a tiny baseline, as written by the checkpoints of
``uvilar train``. A refactor that renames a submodule or changes a shape breaks every saved
run; if that is intended, bump the checkpoint format (``uvilar.engine.checkpoint.FORMAT``) with
a clear error for old files, then regenerate the list::

    python -m tests.model.test_checkpoint_keys --write
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

from uvilar.model.registry import build_model

KEYS = Path(__file__).parent / "data" / "state_keys.json"
# small front ends, written out here rather than taken from the shared tiny fixture: the list
# must not change when the tests' tiny model does
FRONT: dict[str, Any] = {
    "backbone_blocks": (1, 1, 1, 1),
    "backbone_width": 8,
    "dim": 16,
    "bev_x_range_m": (0.0, 12.0),
    "bev_y_range_m": (-6.0, 6.0),
    "pillar_heights_m": (0.0, 1.0),
    "map_width": 8,
}
MODELS: dict[str, tuple[str, dict[str, Any]]] = {
    "uvilar": (
        "uvilar",
        {
            **FRONT,
            "fusion_heads": 2,
            "la_window_px": 4,
            "la_points": 8,
            "la_dim": 8,
            "pose_range_m": 4.0,
            "pose_range_deg": 4.0,
            "pose_bins_xy": 9,
            "pose_bins_yaw": 5,
            "cand_xy": 5,
            "cand_yaw": 3,
            "vote_confidence": True,
        },
    ),
    "template-matching": ("template-matching", {**FRONT, "num_rotations": 5}),
}
# eqs. 12–14 as written (registration_cost: per_cell, registration_gamma: scene): their own parameters
MODELS["uvilar-paper-registration"] = (
    "uvilar",
    {**MODELS["uvilar"][1], "registration_cost": "per_cell", "registration_gamma": "scene"},
)


def state_shapes(name: str) -> dict[str, list[int]]:
    model_name, cfg = MODELS[name]
    model = build_model(model_name, {**cfg, "in_channels": 7, "map_resolution_m": 0.5})
    return {k: list(v.shape) for k, v in model.state_dict().items()}


@pytest.mark.parametrize("name", sorted(MODELS))
def test_parameter_names_and_shapes_are_those_saved_checkpoints_hold(name: str) -> None:
    saved = json.loads(KEYS.read_text())[name]
    now = state_shapes(name)
    assert sorted(set(saved) - set(now)) == [], "entries of saved checkpoints the model no longer has"
    assert sorted(set(now) - set(saved)) == [], "new entries that saved checkpoints lack"
    assert {k: v for k, v in now.items() if saved[k] != v} == {}, "entries whose shape changed"


if __name__ == "__main__" and "--write" in sys.argv:
    blocks = []
    for n in sorted(MODELS):  # one entry a line: reviewable diffs
        rows = ",\n".join(f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in sorted(state_shapes(n).items()))
        blocks.append(f" {json.dumps(n)}: {{\n{rows}\n }}")
    KEYS.write_text("{\n" + ",\n".join(blocks) + "\n}\n")
    print(f"wrote {KEYS}")
