"""The map frame ↔ WGS84: the devkit's own conversion, real poses, other CRSs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from nuscenes.scripts import export_poses

from uvilar.errors import UvilarError
from uvilar.maps.nuscenes.crs import (
    MAP_DIMS_M,
    MAP_NAMES,
    MAP_ORIGINS_LATLON_DEG,
    MapFrame,
    map_crs,
)
from uvilar.maps.projection import local_tmerc

from .conftest import DEMO, MAP


def test_origins_are_the_devkits() -> None:
    assert {k: tuple(v) for k, v in export_poses.REFERENCE_COORDINATES.items()} == MAP_ORIGINS_LATLON_DEG
    assert set(MAP_NAMES) == set(MAP_DIMS_M) == set(MAP_ORIGINS_LATLON_DEG)


@pytest.mark.parametrize("map_name", MAP_NAMES)
def test_frame_matches_the_devkits_latlon_export_to_a_millimetre(map_name: str) -> None:
    w, h = MAP_DIMS_M[map_name]
    rng = np.random.default_rng(1)
    xy = np.column_stack([rng.uniform(1, w, 20), rng.uniform(1, h, 20)])
    poses = [{"timestamp": 0, "translation": [x, y, 0.0]} for x, y in xy]
    ref = export_poses.derive_latlon(map_name, poses)
    frame = MapFrame(map_name)
    lon, lat = frame.to_wgs84(xy[:, 0], xy[:, 1])
    x, y = frame.from_wgs84([r["longitude"] for r in ref], [r["latitude"] for r in ref])
    assert np.max(np.hypot(x - xy[:, 0], y - xy[:, 1])) < 1e-3
    lat0 = np.radians(MAP_ORIGINS_LATLON_DEG[map_name][0])
    err_m = np.hypot(
        (lat - [r["latitude"] for r in ref]) * 111_195, (lon - [r["longitude"] for r in ref]) * 111_195 * np.cos(lat0)
    )
    assert np.max(err_m) < 1e-3
    # origin is the south-west corner: x grows east, y grows north
    lon0, lat0_deg = frame.to_wgs84(0.0, 0.0)
    assert np.isclose(lat0_deg, MAP_ORIGINS_LATLON_DEG[map_name][0]) and np.isclose(
        lon0, MAP_ORIGINS_LATLON_DEG[map_name][1]
    )
    lon_e, lat_n = frame.to_wgs84(100.0, 100.0)
    assert lon_e > lon0 and lat_n > lat0_deg


def test_real_ego_pose_maps_into_one_north_and_into_an_osm_store_crs() -> None:
    ego = np.array(json.loads(DEMO.read_text())["ego2global"])
    x, y = ego[0, 3], ego[1, 3]
    frame = MapFrame(MAP)
    lon, lat = frame.to_wgs84(x, y)
    # one-north, Singapore (the demo sample's log n015-2018-07-24 drives there)
    assert 1.28 < lat < 1.31 and 103.78 < lon < 103.80
    # an OSM store of the city uses a local transverse Mercator: metric distances agree
    osm_crs = local_tmerc(103.79, 1.29)
    ex, ey = frame.to_crs([x, x + 100.0], [y, y], osm_crs)
    assert abs(np.hypot(ex[1] - ex[0], ey[1] - ey[0]) - 100.0) < 0.05
    back = frame.from_wgs84(lon, lat)
    assert abs(back[0] - x) < 1e-6 and abs(back[1] - y) < 1e-6


def test_crs_is_pyproj_readable_and_unknown_maps_are_refused() -> None:
    import pyproj

    crs = pyproj.CRS.from_user_input(map_crs("boston-seaport"))
    assert crs.is_projected and {a.unit_name for a in crs.axis_info} == {"metre"}
    with pytest.raises(UvilarError, match="valid maps: singapore-onenorth, singapore-hollandvillage"):
        MapFrame("singapore-central")
    with pytest.raises(UvilarError, match="not one pyproj understands"):
        MapFrame(MAP).to_crs(0.0, 0.0, "EPSG:999999")


def test_lonlat_bounds_cover_the_map_for_an_osm_bbox() -> None:
    frame = MapFrame("boston-seaport")
    west, south, east, north = frame.lonlat_bounds(margin_m=50.0)
    lat0, lon0 = MAP_ORIGINS_LATLON_DEG["boston-seaport"]
    assert west < lon0 < east and south < lat0 < north
    w, h = MAP_DIMS_M["boston-seaport"]
    x, y = frame.from_wgs84([west, east, west, east], [south, south, north, north])
    assert x.min() <= -50 + 1e-6 and x.max() >= w + 50 - 1e-6 and y.min() <= -50 + 1e-6 and y.max() >= h + 50 - 1e-6
