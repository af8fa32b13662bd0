"""GeoJSON (and GeoPackage) map sources: classes from the taxonomy's rules on properties, the file's CRS,
and the store's rasters against an independent rasterization (pyproj + shapely + cv2.fillPoly of the
same file's polygons, read with json): IoU per class ≥ 0.95, best alignment at zero shift."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import shapely
from pyproj import Transformer
from shapely.geometry import shape

from uvilar.errors import UvilarError
from uvilar.maps.build import build_store
from uvilar.maps.store import TileStore, open_store
from uvilar.maps.vector import GEOJSON, OGR, WGS84, file_crs, property_text

DATA = Path(__file__).resolve().parents[1] / "data" / "geojson"
CITY, UTM, TAXONOMY = DATA / "city.geojson", DATA / "city-utm.geojson", DATA / "taxonomy.json"
RES = 0.25
KIND_OF = {"road": "road", "crossing": "crossing", "building": "building", "divider": "divider", "pole": "pole"}
WIDTH_M = {"divider": 2.0, "pole": 3.0}


def _open(path: Path, **options: str):  # type: ignore[no-untyped-def]
    return GEOJSON.open(path, taxonomy=TAXONOMY, crs=None, bbox_lonlat=None, options=options)


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> TileStore:
    out = tmp_path_factory.mktemp("vector") / "city.zarr"
    return open_store(build_store(_open(CITY), out, resolution_m=RES, quiet=True).path)


# the window compared (store pixels: 256 m × 256 m around the centre) and the reference's supersampling:
# cv2.fillPoly fills a pixel whose centre lies up to ½ px outside a top or left edge, so the reference is
# drawn at SUPER× and area-averaged, which leaves 1 / (2·SUPER) px of that bias
WINDOW_PX, SUPER = 1024, 8


def reference_coverage(store: TileStore, path: Path, window: tuple[int, int]) -> dict[str, np.ndarray]:
    """Each class's coverage (0 … 1) over the window (row0, col0) of ``WINDOW_PX``², drawn independently:
    the file read with json, projected with pyproj, lines and points buffered with shapely to their
    drawn width, polygons (holes cut) filled with cv2.fillPoly at ``SUPER``× and area-averaged."""
    doc = json.loads(path.read_text())
    fwd = Transformer.from_crs("EPSG:4326", store.crs, always_xy=True)
    g = store.grid
    r0, c0 = window
    n = WINDOW_PX * SUPER
    masks = {name: np.zeros((n, n), np.uint8) for name in KIND_OF}
    shift = 4
    for feat in doc["features"]:
        kind = (feat.get("properties") or {}).get("kind")
        if feat["geometry"] is None or kind not in KIND_OF:
            continue
        geom = shape(feat["geometry"])
        parts = list(shapely.get_parts(geom)) if geom.geom_type == "GeometryCollection" else [geom]
        for part in parts:
            want = {"Polygon": "area", "MultiPolygon": "area", "LineString": "line", "Point": "point"}[part.geom_type]
            if want != store.metadata.classes[store.class_index(kind)].kind:
                continue
            part = shapely.transform(part, lambda xy: np.array(fwd.transform(xy[:, 0].tolist(), xy[:, 1].tolist())).T)
            if want != "area":
                part = part.buffer(WIDTH_M[kind] / 2, quad_segs=16)
            for poly in shapely.get_parts(part):
                pts = []
                for ring in (poly.exterior, *poly.interiors):
                    xy = np.asarray(ring.coords)
                    # fine pixels, centres at integers (cv2): store pixel u = (x − x0) / res, edges at integers
                    u = ((xy[:, 0] - g.origin_x_m) / g.resolution_m - c0) * SUPER - 0.5
                    v = ((g.origin_y_m - xy[:, 1]) / g.resolution_m - r0) * SUPER - 0.5
                    pts.append(np.round(np.stack([u, v], axis=1) * (1 << shift)).astype(np.int32))
                cv2.fillPoly(masks[kind], pts, 1, lineType=cv2.LINE_8, shift=shift)
    return {k: m.reshape(WINDOW_PX, SUPER, WINDOW_PX, SUPER).mean(axis=(1, 3)) for k, m in masks.items()}


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.logical_and(a, b).sum() / max(1, np.logical_or(a, b).sum()))


def test_rasters_agree_with_an_independent_rasterization(city: TileStore) -> None:
    g = city.grid
    window = ((g.height_px - WINDOW_PX) // 2, (g.width_px - WINDOW_PX) // 2)
    ref = reference_coverage(city, CITY, window)
    full = city.read(*window, WINDOW_PX, WINDOW_PX)
    for name, cover in ref.items():
        want = cover >= 0.5
        got = full[city.class_index(name)] >= 128
        assert want.any() and got.any(), name
        score = iou(got, want)
        print(f"{name}: IoU {score:.4f}")
        assert score >= 0.95, (name, score)
        # best alignment at zero shift: every one-pixel (and two-pixel) shift agrees less
        shifted = {
            (dy, dx): iou(np.roll(got, (dy, dx), axis=(0, 1)), want)
            for dy in (-2, -1, 0, 1, 2)
            for dx in (-2, -1, 0, 1, 2)
        }
        assert max(shifted, key=shifted.__getitem__) == (0, 0), (name, shifted)


def test_a_legacy_crs_member_is_honoured(tmp_path: Path, city: TileStore) -> None:
    src = _open(UTM)
    assert src.crs == "EPSG:25832" and src.src_crs == "EPSG:25832"
    utm = open_store(build_store(src, tmp_path / "utm.zarr", resolution_m=RES, quiet=True).path)
    # the WGS84 file built in the same CRS (--crs) gives the same map: the file's CRS was applied
    same = GEOJSON.open(CITY, taxonomy=TAXONOMY, crs="EPSG:25832", bbox_lonlat=None, options={})
    wgs = open_store(build_store(same, tmp_path / "wgs.zarr", resolution_m=RES, quiet=True).path)
    assert utm.grid == wgs.grid
    g = utm.grid
    a, b = utm.read(0, 0, g.height_px, g.width_px), wgs.read(0, 0, g.height_px, g.width_px)
    for k, name in enumerate(utm.class_names):
        assert iou(a[k] >= 128, b[k] >= 128) > 0.99, name


def test_the_classes_follow_the_taxonomy_rules(city: TileStore) -> None:
    src = _open(CITY)
    counts: dict[str, int] = {}
    for f in src.features():
        name = city.class_names[f.class_index]
        counts[name] = counts.get(name, 0) + 1
    doc = json.loads(CITY.read_text())
    kinds = [(f["properties"] or {}).get("kind") for f in doc["features"] if f["geometry"] is not None]
    assert counts["road"] == kinds.count("road") and counts["building"] == kinds.count("building")
    assert counts["pole"] == kinds.count("pole")  # the collection's point counts, its line does not
    assert city.metadata.source["kind"] == "geojson" and city.metadata.source["file_crs"] == WGS84


def test_class_attribute_names_the_class(tmp_path: Path) -> None:
    doc = {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "properties": {"cls": "road"},
                "geometry": {
                    "type": "Polygon",
                    "coordinates": [[[8.4, 49.0], [8.401, 49.0], [8.401, 49.001], [8.4, 49.0]]],
                },
            },
            {
                "type": "Feature",
                "properties": {"cls": "divider"},
                "geometry": {"type": "LineString", "coordinates": [[8.4, 49.0005], [8.401, 49.0005]]},
            },
            {
                "type": "Feature",
                "properties": {"cls": "tree"},
                "geometry": {"type": "Point", "coordinates": [8.4, 49.0]},
            },
        ],
    }
    path = tmp_path / "attr.geojson"
    path.write_text(json.dumps(doc))
    tax = tmp_path / "tax.json"
    tax.write_text(json.dumps({"classes": [{"name": "road", "kind": "area"}, {"name": "divider", "kind": "line"}]}))
    src = GEOJSON.open(
        path, taxonomy=tax, crs=None, bbox_lonlat=None, options={"class-attribute": "cls", "width-m": "3"}
    )
    feats = list(src.features())
    assert [(f.class_index, f.width_m) for f in feats] == [(0, 0.0), (1, 3.0)]
    with pytest.raises(UvilarError, match=r"no feature .* has the property 'kind'.*its properties: cls"):
        GEOJSON.open(path, taxonomy=tax, crs=None, bbox_lonlat=None, options={"class-attribute": "kind"})


def test_property_values_as_text() -> None:
    assert [property_text(v) for v in ("a", 3, 3.5, True, False, None, [1], {"a": 1}, float("nan"))] == [
        "a",
        "3",
        "3.5",
        "true",
        "false",
        None,
        None,
        None,
        None,
    ]


def test_crs_members() -> None:
    assert file_crs(None, "f") == WGS84
    assert file_crs({"type": "name", "properties": {"name": "urn:ogc:def:crs:OGC:1.3:CRS84"}}, "f") == WGS84
    assert file_crs({"type": "name", "properties": {"name": "EPSG:4326"}}, "f") == WGS84
    assert file_crs({"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::3857"}}, "f") == "EPSG:3857"
    with pytest.raises(UvilarError, match="only type 'name' is read"):
        file_crs({"type": "link", "properties": {"href": "http://example.com/crs"}}, "f")
    with pytest.raises(UvilarError, match="pyproj does not know"):
        file_crs({"type": "name", "properties": {"name": "EPSG:999999"}}, "f")
    with pytest.raises(UvilarError, match="not WGS84"):
        file_crs({"type": "name", "properties": {"name": "EPSG:4230"}}, "f")  # ED50: another ellipsoid


def test_geopackage_through_pyogrio_equals_the_geojson(tmp_path: Path, city: TileStore) -> None:
    pyogrio = pytest.importorskip("pyogrio")
    gpkg = tmp_path / "city.gpkg"
    # ogr2ogr's job, done with pyogrio itself: polygons only (a GeoPackage layer has one geometry type)
    doc = json.loads(CITY.read_text())
    polys = [
        f for f in doc["features"] if f["geometry"] is not None and f["geometry"]["type"] in ("Polygon", "MultiPolygon")
    ]
    geoms = np.array(
        [
            shapely.to_wkb(
                shapely.geometry.MultiPolygon([shape(f["geometry"])])
                if f["geometry"]["type"] == "Polygon"
                else shape(f["geometry"])
            )
            for f in polys
        ],
        dtype=object,
    )
    kinds = np.array([f["properties"]["kind"] for f in polys], dtype=object)
    pyogrio.raw.write(gpkg, geoms, [kinds], ["kind"], crs="EPSG:4326", geometry_type="MultiPolygon", driver="GPKG")
    src = OGR.open(gpkg, taxonomy=TAXONOMY, crs=city.crs, bbox_lonlat=None, options={})
    store = open_store(build_store(src, tmp_path / "gpkg.zarr", resolution_m=RES, quiet=True).path)
    assert store.metadata.source["kind"] == "ogr"
    for name in ("road", "building", "crossing"):
        a = store.crop(0.0, 0.0, 0.0, 500.0)[store.class_index(name)]
        b = city.crop(0.0, 0.0, 0.0, 500.0)[city.class_index(name)]
        assert iou(a >= 128, b >= 128) > 0.99, name


@pytest.mark.slow
@pytest.mark.usefixtures("one_torch_thread")
def test_geojson_store_to_fine_set_train_and_evaluate(tmp_path: Path, tiny_run_config: Any) -> None:
    """Your own drive over your own GIS map: GeoJSON → store, a custom table of lon/lat fixes along
    the middle street → fine set → train a step → evaluate."""
    import yaml
    from pyproj import Geod
    from uvilar.cli.main import main

    from uvilar.datasets.samples import read_sample_set

    store = tmp_path / "city.zarr"
    assert main(["maps", "build", str(CITY), "--taxonomy", str(TAXONOMY), "--out", str(store), "-q"]) == 0
    geod, centre = Geod(ellps="WGS84"), (8.4037, 49.0069)  # the generator's centre; street 3 runs east through it
    rows = [
        "frame_id,camera,image_path,fx,fy,cx,cy,cam_x_m,cam_z_m,cam_pitch_deg,lat_deg,lon_deg,heading_deg,timestamp_s"
    ]
    for i in range(8):
        lon, lat, _ = geod.fwd(*centre, 90.0, -70.0 + 20.0 * i)
        cv2.imwrite(str(tmp_path / f"f{i}.png"), np.full((96, 128, 3), 40 + 20 * i, np.uint8))
        rows.append(f"f{i},front,f{i}.png,100,100,63.5,47.5,1.5,1.6,0,{lat:.9f},{lon:.9f},90,{0.5 * i}")
    (tmp_path / "drive.csv").write_text("\n".join(rows) + "\n")
    sset = tmp_path / "fine"
    args = ["datasets", "prepare", "custom", "--table", str(tmp_path / "drive.csv"), "--store", str(store)]
    assert main([*args, "--noise", "fine", "--crop-size-m", "64", "--out", str(sset), "--quiet"]) == 0
    samples = read_sample_set(sset).samples
    assert len(samples) == 8
    st = open_store(store)
    for s in samples:  # every fix lies on the street: road under the pose
        assert st.crop(*s.frame.pose, 4.0)[st.class_index("road")].mean() > 200
    config = tmp_path / "tiny.yaml"
    config.write_text(
        yaml.safe_dump(tiny_run_config(data={"map_resolution_m": 1.0}, pose_range_m=4.0, pose_range_deg=4.0))
    )
    out = tmp_path / "run"
    train = ["train", "--data", str(sset), "--config", str(config), "--train-split", "all", "--no-val"]
    assert main([*train, "--out", str(out), "--max-steps", "1", "-q"]) == 0
    pred = tmp_path / "pred"
    ckpt = str(out / "checkpoints" / "best.pt")
    assert (
        main(["evaluate", "--checkpoint", ckpt, "--data", str(sset), "--split", "all", "--out", str(pred), "-q"]) == 0
    )
    summary = json.loads((pred / "evaluation.json").read_text())["summary"]
    assert summary["num_frames"] == 8 and np.isfinite(summary["orientation_deg_mae"])


def test_the_committed_fixture_is_its_generators_output(tmp_path: Path) -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("generate_geojson", DATA.parent / "generate_geojson.py")
    assert spec is not None and spec.loader is not None
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    for name, path in gen.generate(tmp_path).items():
        assert path.read_bytes() == (DATA / path.name).read_bytes(), name
