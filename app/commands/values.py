"""Checks of command-line numbers that several commands share."""

from __future__ import annotations

import math
from collections import Counter

from app.steps.fe_mesh import ELEMENT_VOLUME_RANGE_MM3


def element_volume_mm3(value: float, option: str = "--element-volume") -> float:
    """An element volume given in mm^3, checked against the planner's range
    (:data:`app.steps.fe_mesh.ELEMENT_VOLUME_RANGE_MM3`, the range the UI and the API take):
    ValueError otherwise. Beyond it the built-in tongue is either a handful of elements whose
    nodes are nearly all fixed (30,000 mm^3 gave 4 elements that "converged") or millions."""
    lo, hi = ELEMENT_VOLUME_RANGE_MM3
    v = float(value)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ValueError(
            f"{option} must be between {lo:g} and {hi:g} mm^3 (the paper's sizes are 16, 39 "
            f"and 141), got {value:g} mm^3"
        )
    return v


def repeated(option: str, values, shown=str) -> None:
    """ValueError naming the values ``option`` gives more than once (each ``shown``)."""
    twice = [v for v, k in Counter(values).items() if k > 1]
    if twice:
        raise ValueError(f"{option} names {', '.join(shown(v) for v in twice)} twice")
