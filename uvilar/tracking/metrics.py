"""Metrics of tracking runs: the paper's errors per drive and overall, lost frames, recovery, NEES.

They live in :mod:`uvilar.metrics` (shared with :mod:`uvilar.engine.evaluate` without an import
loop between the engine and tracking); this module names them where tracking code looks for them.
"""

from __future__ import annotations

from uvilar.metrics import LOST_M, format_tracking, tracking_summary

__all__ = ["LOST_M", "format_tracking", "tracking_summary"]
