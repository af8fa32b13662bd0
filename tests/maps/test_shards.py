"""The spec-level shard and chunk writers must produce what zarr itself reads back."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uvilar.maps.grid import Grid


def test_spec_shard_writer_reads_back_through_zarr(tmp_path: Path) -> None:
    import zarr

    from uvilar.maps.shards import SHARD_PX, write_shard
    from uvilar.maps.store import create_coverage_array

    rng = np.random.default_rng(3)
    block = np.zeros((3, SHARD_PX, SHARD_PX), np.uint8)
    block[0, 100:900, 1500:1600] = rng.integers(1, 256, (800, 100))  # spans inner chunks
    block[2, -5:, :7] = 255  # last chunk row of the last class; class 1 stays empty
    grid = Grid(0.0, 0.0, 0.25, 2 * SHARD_PX, SHARD_PX)
    group = zarr.open_group(str(tmp_path / "s.zarr"), mode="w")
    arr = create_coverage_array(group, 3, grid)
    arr[:, :, SHARD_PX:] = block  # zarr-python's own writer, shard (0, 1)
    assert write_shard(tmp_path / "s.zarr", 0, 0, block)  # ours, shard (0, 0)
    assert not write_shard(tmp_path / "s.zarr", 0, 5, np.zeros_like(block))
    back = zarr.open_group(str(tmp_path / "s.zarr"), mode="r")["coverage"]
    np.testing.assert_array_equal(np.asarray(back[:, :, :SHARD_PX]), block)
    np.testing.assert_array_equal(np.asarray(back[:, :, SHARD_PX:]), block)
    ours = (tmp_path / "s.zarr" / "coverage" / "c" / "0" / "0" / "0").stat().st_size
    theirs = (tmp_path / "s.zarr" / "coverage" / "c" / "0" / "0" / "1").stat().st_size
    assert ours == theirs  # same chunks, same codecs, same index: only the chunk order may differ


def test_overview_chunk_writer_reads_back_through_zarr(tmp_path: Path) -> None:
    import zarr

    from uvilar.maps.shards import SHARD_PX, reduce_block, write_overview_chunk
    from uvilar.maps.store import create_overview_array

    block = np.zeros((2, SHARD_PX, SHARD_PX), np.uint8)
    block[1, 64:200, 1000:1700] = 255
    block[0, 8:16, 8:12] = 100
    grid = Grid(0.0, 0.0, 0.25, 2 * SHARD_PX, 2 * SHARD_PX)
    create_overview_array(zarr.open_group(str(tmp_path / "s.zarr"), mode="w"), 2, grid)
    overview = reduce_block(block)
    assert overview[0, 1, 1] == 50 and overview[1, 10, 130] == 255  # 8×8 box averages
    write_overview_chunk(tmp_path / "s.zarr", 1, 0, overview)
    back = np.asarray(zarr.open_group(str(tmp_path / "s.zarr"), mode="r")["overview"])
    np.testing.assert_array_equal(back[:, 256:, :256], overview)
    assert not back[:, :256].any() and not back[:, :, 256:].any()
