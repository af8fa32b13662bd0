"""The fast shard reader checks what it reads: codecs, index checksums, chunk checksums."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr
from zarr.codecs import BloscCodec, BytesCodec, GzipCodec, ShardingCodec

from uvilar.errors import UvilarError
from uvilar.maps.grid import Grid
from uvilar.maps.store import StoreMetadata, TileStore, open_store, write_store

POSES = ((10.0, -20.0, 0.4), (-60.0, 35.0, 2.5), (80.0, 90.0, -1.2))


@pytest.fixture(scope="module")
def small(berlin_store: TileStore, tmp_path_factory: pytest.TempPathFactory) -> TileStore:
    """The middle 256 m of the Berlin store, written by zarr's own writer in the store layout."""
    coverage = berlin_store.read(1024, 1024, 1024, 1024)
    x0, y0 = berlin_store.grid.pixel_to_world(1024, 1024)
    m = berlin_store.metadata
    grid = Grid(float(x0), float(y0), 0.25, 1024, 1024)
    meta = StoreMetadata(m.crs, grid, m.classes, m.source, m.builder_version, m.build_time, m.options)
    return write_store(tmp_path_factory.mktemp("small") / "small.zarr", coverage, meta)


def _centre(store: TileStore) -> tuple[float, float]:
    x0, y0, x1, y1 = store.grid.bounds_m
    return (x0 + x1) / 2, (y0 + y1) / 2


def _crops(store: TileStore, cx: float, cy: float) -> list[np.ndarray]:
    out = []
    for dx, dy, yaw in POSES:
        for res, how in ((0.25, "exact"), (1.0, "exact"), (1.0, "box"), (1.0, "level"), (2.0, "level")):
            out.append(store.crop(cx + dx / 3, cy + dy / 3, yaw, 60.0, resolution_m=res, sampling=how))
    return out


def _rewrite(store: TileStore, out: Path, layout: str) -> TileStore:
    """Copy a store array by array through zarr-python's generic writer in another layout."""
    src = zarr.open_group(str(store.path), mode="r")
    group = zarr.open_group(str(out), mode="w")
    for f in store.level_factors:
        name = store.levels[f].array
        data = np.asarray(store.level_array(f)[...])
        c = data.shape[0]
        if layout == "sharded-gzip-index-first":
            shard = (c, 2048 // f, 2048 // f)  # the store's shard shape: only the codecs differ
            arr = group.create_array(
                name,
                shape=data.shape,
                dtype="uint8",
                chunks=shard,
                compressors=None,
                serializer=ShardingCodec(
                    chunk_shape=(1, min(512, shard[1]), min(512, shard[2])),
                    codecs=[BytesCodec(), GzipCodec(level=1)],
                    index_location="start",
                ),
                fill_value=0,
            )
        else:  # plain chunks of the shards' shape, blosc
            arr = group.create_array(
                name,
                shape=data.shape,
                dtype="uint8",
                chunks=(c, 2048 // f, 2048 // f),
                compressors=BloscCodec(cname="lz4"),
                fill_value=0,
            )
        arr[...] = data
    group.attrs.update(src.attrs.asdict())
    return open_store(out)


def test_built_store_is_read_by_the_fast_reader(berlin_store: TileStore, small: TileStore) -> None:
    for store in (berlin_store, small):  # shards from the builder's encoder and from zarr's writer
        assert [store.reader(f) for f in (1, 2, 4)] == ["fast"] * 3
        assert store.reader(8).startswith("zarr")


@pytest.mark.parametrize("layout", ["sharded-gzip-index-first", "plain-blosc"])
def test_store_rewritten_by_zarr_reads_the_same(small: TileStore, tmp_path: Path, layout: str) -> None:
    other = _rewrite(small, tmp_path / "other.zarr", layout)
    reasons = [other.reader(f) for f in other.level_factors]
    assert all(r.startswith("zarr (") for r in reasons), reasons
    assert (
        "inner codecs ['bytes', 'gzip']" if layout.startswith("sharded") else "not one sharding_indexed"
    ) in reasons[0]
    cx, cy = _centre(small)
    for a, b in zip(_crops(other, cx, cy), _crops(small, cx, cy), strict=True):
        np.testing.assert_array_equal(a, b)
    assert sum(int(c.sum()) for c in _crops(small, cx, cy)) > 0


def _copy(store: TileStore, out: Path) -> tuple[Path, Path]:
    shutil.copytree(store.path, out)
    shards = sorted((out / "coverage" / "c").rglob("*"))
    shard = max((p for p in shards if p.is_file()), key=lambda p: p.stat().st_size)
    return out, shard


def _crop_over(store: TileStore, shard: Path) -> np.ndarray:
    """A crop over the middle of shard file .../c/0/ROW/COL of the full-resolution level."""
    row, col = int(shard.parent.name), int(shard.name)
    x, y = store.grid.pixel_to_world((col + 0.5) * 2048, (row + 0.5) * 2048)
    return store.crop(float(x), float(y), 0.7, 100.0)


def test_corrupt_shard_index_is_an_error_naming_the_file(berlin_store: TileStore, tmp_path: Path) -> None:
    out, shard = _copy(berlin_store, tmp_path / "s.zarr")
    data = bytearray(shard.read_bytes())
    data[-40] ^= 0x01  # one bit of the index: an offset, a length or the empty marker
    shard.write_bytes(bytes(data))
    with pytest.raises(UvilarError, match=rf"{shard}.*crc32c checksum of its index.*--force"):
        _crop_over(open_store(out), shard)


def test_corrupt_chunk_bytes_are_an_error(berlin_store: TileStore, tmp_path: Path) -> None:
    out, shard = _copy(berlin_store, tmp_path / "s.zarr")
    data = bytearray(shard.read_bytes())
    for pos in range(100, len(data) // 2, 997):  # many chunks' compressed bytes
        data[pos] ^= 0x10
    shard.write_bytes(bytes(data))
    with pytest.raises(UvilarError, match=rf"{shard} is corrupt \(chunk of class \d+ does not decode"):
        _crop_over(open_store(out), shard)


def test_truncated_shard_is_an_error(berlin_store: TileStore, tmp_path: Path) -> None:
    out, shard = _copy(berlin_store, tmp_path / "s.zarr")
    shard.write_bytes(shard.read_bytes()[:100])
    with pytest.raises(UvilarError, match=rf"{shard} is corrupt \(100 bytes, shorter than its"):
        _crop_over(open_store(out), shard)


def test_corruption_read_through_zarr_is_an_error_too(small: TileStore, tmp_path: Path) -> None:
    other = _rewrite(small, tmp_path / "other.zarr", "sharded-gzip-index-first")
    shard = other.path / "coverage" / "c" / "0" / "0" / "0"
    data = bytearray(shard.read_bytes())
    data[5] ^= 0x01  # the index is first in this layout
    shard.write_bytes(bytes(data))
    cx, cy = _centre(small)
    with pytest.raises(UvilarError, match=r"cannot read chunk .* through zarr: .*--force"):
        open_store(other.path).crop(cx - 64.0, cy + 64.0, 0.3, 60.0)


def test_file_url_store_reads_like_the_local_one_at_every_level(berlin_store: TileStore) -> None:
    import pickle

    remote = open_store(f"file://{berlin_store.path}", allow_remote=True)
    assert remote.reader(1).startswith("zarr (an fsspec URL")
    cx, cy = _centre(berlin_store)
    for a, b in zip(_crops(remote, cx, cy), _crops(berlin_store, cx, cy), strict=True):
        np.testing.assert_array_equal(a, b)
    clone = pickle.loads(pickle.dumps(remote))  # as DataLoader workers receive it, still allowed
    np.testing.assert_array_equal(
        clone.crop(cx, cy, 1.0, 40.0, resolution_m=0.5), berlin_store.crop(cx, cy, 1.0, 40.0, resolution_m=0.5)
    )


def test_swapped_index_entries_are_an_error_not_swapped_classes(berlin_store: TileStore, tmp_path: Path) -> None:
    """Two classes' entries of one chunk swapped in a shard index (the crc32c left as it was): zarr
    rejects the shard, and so does the fast reader, naming the file and the fix."""
    out, shard = _copy(berlin_store, tmp_path / "s.zarr")
    c = berlin_store.num_classes
    data = bytearray(shard.read_bytes())
    nbytes = c * 4 * 4 * 16
    index = np.frombuffer(bytes(data[-(nbytes + 4) : -4]), "<u8").reshape(c, 4, 4, 2).copy()
    used = index[..., 0] != np.iinfo(np.uint64).max
    i, j = max(((i, j) for i in (1, 2) for j in (1, 2)), key=lambda ij: used[:, ij[0], ij[1]].sum())
    k1, k2 = np.flatnonzero(used[:, i, j])[:2]
    index[[k1, k2], i, j] = index[[k2, k1], i, j]
    data[-(nbytes + 4) : -4] = index.tobytes()
    shard.write_bytes(bytes(data))
    store = open_store(out)
    with pytest.raises(UvilarError, match=rf"{shard}.*crc32c checksum of its index.*--force"):
        _crop_over(store, shard)
    row, col = int(shard.parent.name), int(shard.name)
    with pytest.raises(Exception, match=r"(?i)checksum|crc"):
        np.asarray(store.array[:, row * 2048 : row * 2048 + 512, col * 2048 : col * 2048 + 512])


@pytest.mark.parametrize("factor", [1, 2, 4, 8])
def test_a_deleted_shard_is_an_error_not_empty_map(berlin_store: TileStore, tmp_path: Path, factor: int) -> None:
    out, shard = _copy(berlin_store, tmp_path / "s.zarr")
    row, col = int(shard.parent.name), int(shard.name)
    deleted = out / berlin_store.levels[factor].array / "c" / "0" / str(row) / str(col)
    deleted.unlink()
    store = open_store(out)
    x, y = store.grid.pixel_to_world((col + 0.5) * 2048, (row + 0.5) * 2048)
    with pytest.raises(UvilarError, match=rf"{deleted} is missing, though the store's metadata lists it.*--force"):
        store.crop(float(x), float(y), 0.7, 100.0, resolution_m=0.25 * factor, sampling="level")
    assert store.missing_files() == [deleted]


def test_info_reports_a_deleted_shard(berlin_store: TileStore, tmp_path: Path) -> None:
    from uvilar.maps.info import store_info

    out, shard = _copy(berlin_store, tmp_path / "s.zarr")
    shard.unlink()
    with pytest.raises(UvilarError, match=r"missing 1 shard file\(s\) that its metadata lists.*--force"):
        store_info(open_store(out))


def test_unlisted_shards_are_empty_map(berlin_store: TileStore) -> None:
    """Blocks that the build left empty are absent and read as zeros, as zarr reads them."""
    written = {tuple(rc) for rc in berlin_store.metadata.stats["shards"]}
    rows, cols = -(-berlin_store.grid.height_px // 2048), -(-berlin_store.grid.width_px // 2048)
    assert len(written) == berlin_store.metadata.stats["shards_written"] <= rows * cols
    assert berlin_store.missing_files() == []


def test_a_store_rechunked_by_zarr_is_not_checked_file_by_file(small: TileStore, tmp_path: Path) -> None:
    """Chunk files of another shape are not the build's blocks: no shard is reported missing."""
    src = zarr.open_group(str(small.path), mode="r")
    group = zarr.open_group(str(tmp_path / "re.zarr"), mode="w")
    for f in small.level_factors:
        data = np.asarray(small.level_array(f)[...])
        arr = group.create_array(
            small.levels[f].array, shape=data.shape, dtype="uint8", chunks=(data.shape[0], 128, 128), fill_value=0
        )
        arr[...] = data
    attrs = src.attrs.asdict()
    attrs["uvilar"]["stats"]["shards"] = [[0, 0], [5, 5]]  # listed, and no file of that name
    group.attrs.update(attrs)
    other = open_store(tmp_path / "re.zarr")
    assert other.missing_files() == []
    cx, cy = _centre(small)
    np.testing.assert_array_equal(other.crop(cx, cy, 0.3, 60.0), small.crop(cx, cy, 0.3, 60.0))
