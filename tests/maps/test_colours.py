"""The one class compositor: layers, opacity, channel layouts and the palette check."""

from __future__ import annotations

import numpy as np
import pytest

from uvilar.errors import UvilarError
from uvilar.maps.colours import blend_classes, class_colours, layer_order
from uvilar.maps.taxonomy import ClassInfo


def test_full_coverage_takes_the_class_colour_and_later_layers_cover_earlier() -> None:
    cov = np.zeros((2, 1, 2), np.uint8)
    cov[:, 0, 0] = 255  # both classes cover pixel 0; none covers pixel 1
    colours = [(255, 0, 0), (0, 0, 255)]
    img = blend_classes(cov, colours, (10, 20, 30))
    np.testing.assert_array_equal(img[0, 0], (0, 0, 255))  # the last layer is on top
    np.testing.assert_array_equal(img[0, 1], (10, 20, 30))  # the background where nothing is
    np.testing.assert_array_equal(blend_classes(cov, colours, (10, 20, 30), order=[1, 0])[0, 0], (255, 0, 0))


def test_opacity_full_scale_and_channel_axis() -> None:
    cov = np.full((1, 2, 2), 0.5, np.float32)
    img = blend_classes(cov, [(0.0, 0.0, 0.0)], (1.0, 1.0, 1.0), full=1.0, opacity=0.8, dtype=np.float64)
    np.testing.assert_allclose(img, 0.6)  # white under black at alpha 0.5 × 0.8
    last = blend_classes(
        np.moveaxis(cov, 0, -1),
        [(0.0, 0.0, 0.0)],
        (1.0, 1.0, 1.0),
        full=1.0,
        opacity=0.8,
        channel_axis=-1,
        dtype=np.float64,
    )
    np.testing.assert_array_equal(img, last)
    over = blend_classes(np.full((1, 1, 1), 3.0), [(0.0, 0.0, 0.0)], (1.0, 1.0, 1.0), full=1.0)
    np.testing.assert_allclose(over, 0.0)  # coverage above full is clipped to full


def test_areas_go_under_lines_under_points_and_bad_colours_name_the_class() -> None:
    classes = [
        ClassInfo("poi", "point", color="#000000"),
        ClassInfo("road", "line", color="#808080"),
        ClassInfo("park", "area", color="#00ff00"),
    ]
    assert layer_order(classes) == [2, 1, 0]
    np.testing.assert_array_equal(class_colours(classes), [(0, 0, 0), (128, 128, 128), (0, 255, 0)])
    with pytest.raises(UvilarError, match=r"store s: class 'bad': colour 'red' is not #RRGGBB"):
        class_colours([ClassInfo("bad", "area", color="red")], "store s")
