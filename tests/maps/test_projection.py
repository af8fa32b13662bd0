import numpy as np
import pytest

from uvilar.errors import UvilarError
from uvilar.maps.projection import Projector


@pytest.mark.parametrize(
    "box",
    [
        (7.349, 43.71, 7.491, 43.77),  # Monaco
        (9.471, 47.047, 9.636, 47.271),  # Liechtenstein
        (1.41, 42.43, 1.79, 42.66),  # Andorra
    ],
)
def test_local_tmerc_round_trip_under_1cm(box: tuple[float, float, float, float]) -> None:
    p = Projector.for_bounds(*box)
    rng = np.random.default_rng(0)
    lon = rng.uniform(box[0], box[2], 2000)
    lat = rng.uniform(box[1], box[3], 2000)
    x, y = p.forward(lon, lat)
    lon2, lat2 = p.inverse(x, y)
    x2, y2 = p.forward(lon2, lat2)
    assert np.max(np.hypot(x2 - x, y2 - y)) < 0.01
    # degrees back within 1e-9 (≈ 0.1 mm)
    assert np.max(np.abs(lon2 - lon)) < 1e-9 and np.max(np.abs(lat2 - lat)) < 1e-9
    assert p.check_fits(*box) < 0.01


def test_local_tmerc_is_metric() -> None:
    p = Projector.for_bounds(7.40, 43.70, 7.44, 43.74)
    x, y = p.forward([7.42, 7.42], [43.72, 43.73])
    # 0.01° of latitude is about 1111 m
    assert abs(y[1] - y[0] - 1111.6) < 2.0 and abs(x[1] - x[0]) < 1e-6


def test_geographic_crs_is_rejected() -> None:
    with pytest.raises(UvilarError, match="not a projected CRS"):
        Projector("EPSG:4326")


def test_far_utm_zone_does_not_fit() -> None:
    # UTM 10N (California) for Monaco: far outside its zone
    with pytest.raises(UvilarError, match="does not fit"):
        Projector("EPSG:32610").check_fits(7.349, 43.71, 7.491, 43.77)


def test_matching_utm_zone_fits() -> None:
    assert Projector("EPSG:32632").check_fits(7.349, 43.71, 7.491, 43.77) < 0.01


def test_unknown_crs_message() -> None:
    with pytest.raises(UvilarError, match="not a CRS pyproj understands"):
        Projector("EPSG:999999")


def test_lonlat_to_crs_places_a_point_or_names_the_crs() -> None:
    from uvilar.maps.projection import lonlat_to_crs

    x, y = lonlat_to_crs(9.0, 0.0, "EPSG:32632")  # UTM 32N's central meridian on the equator
    assert x == pytest.approx(500_000.0) and y == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(UvilarError, match="'nope' is not one pyproj understands"):
        lonlat_to_crs(9.0, 0.0, "nope")
