"""Figures written to files, drawn without pyplot.

A :class:`matplotlib.figure.Figure` on its own Agg canvas never touches pyplot's global
backend, so importing or calling uvilar keeps whatever backend the user chose (a
notebook's inline backend, a GUI); nothing here runs at import time.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from uvilar.io import atomic_file

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def new_figure(**kwargs: Any) -> Figure:
    """A figure with its own Agg canvas; ``kwargs`` go to :class:`~matplotlib.figure.Figure`
    (``figsize``, ``dpi``, ``layout``…)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | Path, **kwargs: Any) -> Path:
    """Write ``fig`` to ``path`` atomically (a temporary file beside it, then a rename); the
    format follows the suffix; ``kwargs`` go to ``savefig`` (``dpi``, ``bbox_inches``…)."""
    out = Path(path)
    kwargs.setdefault("format", out.suffix.lstrip(".").lower() or "png")
    with atomic_file(out) as tmp:
        fig.savefig(tmp, **kwargs)
    return out
