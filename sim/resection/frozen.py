"""Read-only array copies for the frozen values of this package."""

from __future__ import annotations

import numpy as np


def readonly(array, dtype=None) -> np.ndarray:
    """A read-only copy of ``array`` (so a frozen value's arrays cannot be edited in place)."""
    out = np.array(array, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out
