"""pyproj, once: a cached transformer per CRS pair and a transform that takes any array size.

Every stage that changes CRS (the map builders' frames, the dataset adapters' fixes, the
prediction writer) goes through :func:`transformer` and :func:`transform_xy`, so the
``always_xy`` axis order, the error text of a CRS pyproj does not know and the size-1 work-around
live in one place.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError

from uvilar.errors import UvilarError


@lru_cache(maxsize=32)
def transformer(src: str, dst: str) -> Transformer:
    """A cached ``always_xy`` transformer from CRS ``src`` to ``dst`` (any form pyproj reads: an
    ``EPSG:…`` code, a PROJ string, WKT); lon/lat order for geographic CRSs. A CRS pyproj does not
    know raises a :class:`~uvilar.errors.UvilarError` naming both."""
    try:
        return Transformer.from_crs(CRS.from_user_input(src), CRS.from_user_input(dst), always_xy=True)
    except CRSError as e:
        raise UvilarError(f"cannot build a transform from {src!r} to {dst!r}: {e}") from e


def transform_xy(t: Transformer, a: ArrayLike, b: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``t.transform(a, b)`` → float64 arrays of the inputs' shape (any shape, one value included)."""
    a_arr, b_arr = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a_arr.size == 1:
        # pyproj takes size-1 arrays down its scalar path, which numpy ≥ 1.25 deprecates: pass floats
        x, y = t.transform(float(a_arr.reshape(-1)[0]), float(b_arr.reshape(-1)[0]))
        return np.full(a_arr.shape, x, dtype=np.float64), np.full(b_arr.shape, y, dtype=np.float64)
    x, y = t.transform(a_arr, b_arr)
    return np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
