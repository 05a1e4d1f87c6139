"""Rows spread evenly along a range: the few samples a check, a calibration, a timing or a figure looks at
(export's parity samples, int8 calibration images and variants' R@1 samples; the benchmark drivers' samples; the
contact sheet's samples per condition)."""

from __future__ import annotations

import numpy as np


def evenly(count: int, most: int) -> np.ndarray:
    """Row indices: at most `most` of `count` rows, spread evenly from the first to the last, rounded to the nearest
    row (all of them when there are no more; none for `most` 0; the first alone for `most` 1)."""
    if count == 0:
        return np.zeros(0, np.int64)
    return np.unique(np.linspace(0, count - 1, min(count, most)).round().astype(np.int64))
