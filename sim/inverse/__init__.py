"""Inverse simulation: muscle excitations that bring tracked points to target positions."""

from sim.inverse.tracking import (
    ForwardSolveError,
    InverseError,
    InverseOptions,
    InverseResult,
    Response,
    TrackedModel,
    solve_inverse,
)

__all__ = [
    "ForwardSolveError",
    "InverseError",
    "InverseOptions",
    "InverseResult",
    "Response",
    "TrackedModel",
    "solve_inverse",
]
