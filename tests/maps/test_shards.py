"""The spec-level shard and chunk writers must produce what zarr itself reads back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from uvilar.maps.grid import Grid


@pytest.mark.parametrize("factor", [1, 2, 4])
def test_spec_shard_writer_reads_back_through_zarr(tmp_path: Path, factor: int) -> None:
    import zarr

    from uvilar.maps.shards import level_array_name, level_shard_px, write_shard
    from uvilar.maps.store import create_level_arrays

    px = level_shard_px(factor)
    rng = np.random.default_rng(3)
    block = np.zeros((3, px, px), np.uint8)
    block[0, 100:400, px - 100 : px - 3] = rng.integers(1, 256, (300, 97))  # spans inner chunks at 1×, 2×
    block[2, -5:, :7] = 255  # last chunk row of the last class; class 1 stays empty
    grid = Grid(0.0, 0.0, 0.25, 2 * 2048, 2048)
    group = zarr.open_group(str(tmp_path / "s.zarr"), mode="w")
    create_level_arrays(group, 3, grid)
    arr = group[level_array_name(factor)]
    assert isinstance(arr, zarr.Array)
    arr[:, :, px:] = block  # zarr-python's own writer, shard (0, 1)
    assert write_shard(tmp_path / "s.zarr", 0, 0, block, factor=factor)  # ours, shard (0, 0)
    assert not write_shard(tmp_path / "s.zarr", 0, 5, np.zeros_like(block), factor=factor)
    back = zarr.open_group(str(tmp_path / "s.zarr"), mode="r")[level_array_name(factor)]
    assert isinstance(back, zarr.Array)
    np.testing.assert_array_equal(np.asarray(back[:, :, :px]), block)
    np.testing.assert_array_equal(np.asarray(back[:, :, px:]), block)
    shards = tmp_path / "s.zarr" / level_array_name(factor) / "c" / "0" / "0"
    # same chunks, same codecs, same index: only the chunk order may differ
    assert (shards / "0").stat().st_size == (shards / "1").stat().st_size


def test_block_levels_are_box_averages_and_read_back_through_zarr(tmp_path: Path) -> None:
    import zarr

    from uvilar.maps.shards import SHARD_PX, block_pyramid, write_block_levels
    from uvilar.maps.store import create_level_arrays

    block = np.zeros((2, SHARD_PX, SHARD_PX), np.uint8)
    block[1, 64:200, 1000:1700] = 255
    block[0, 8:16, 8:12] = 100
    grid = Grid(0.0, 0.0, 0.25, 2 * SHARD_PX, 2 * SHARD_PX)
    create_level_arrays(zarr.open_group(str(tmp_path / "s.zarr"), mode="w"), 2, grid)
    levels = block_pyramid(block)
    assert levels[2][0, 4, 4] == 100 and levels[4][0, 2, 2] == 100 and levels[8][0, 1, 1] == 50
    for f in (2, 4, 8):  # each level is the f × f box mean of the block, to uint8 rounding
        expected = block.reshape(2, SHARD_PX // f, f, SHARD_PX // f, f).mean(axis=(2, 4))
        assert np.abs(levels[f] - expected).max() <= 1.0
    assert write_block_levels(tmp_path / "s.zarr", 1, 0, levels)
    group = zarr.open_group(str(tmp_path / "s.zarr"), mode="r")
    for f, name in ((1, "coverage"), (2, "coverage_2x"), (4, "coverage_4x"), (8, "overview")):
        back = np.asarray(group[name])
        n = SHARD_PX // f
        np.testing.assert_array_equal(back[:, n:, :n], levels[f])
        assert not back[:, :n].any() and not back[:, :, n:].any()


def test_levels_and_shards_from_drawn_boxes_equal_those_of_the_whole_block() -> None:
    """Reducing only a class's drawn box (grown to multiples of 8) and encoding only its touched
    chunks give exactly what the whole block gives: the build skips work, never changes bytes."""
    from uvilar.maps.shards import (
        SHARD_PX,
        ShardEncoder,
        block_pyramid,
        encode_shard,
        plane_pyramid,
    )

    rng = np.random.default_rng(5)
    block = np.zeros((2, SHARD_PX, SHARD_PX), np.uint8)
    block[0, 601:977, 1033:1500] = rng.integers(0, 256, (376, 467))
    box = (601, 977, 1033, 1500)
    cells = np.zeros((4, 4), bool)
    cells[1, 2] = cells[1, 1] = True  # 601..977 → chunk row 1; 1033..1500 → chunk col 2 (and a spare one)
    full = block_pyramid(block)
    for f, plane in plane_pyramid(block[0], box).items():
        np.testing.assert_array_equal(plane, full[f][0])
    encoder = ShardEncoder(2, SHARD_PX)
    encoder.add(0, block[0], cells)
    assert encoder.finish() == encode_shard(block)  # the spare all-zero chunk is left out by its bytes
    empty = ShardEncoder(2, SHARD_PX)
    empty.add(1, block[1])
    assert empty.finish() is None
