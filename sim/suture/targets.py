"""The wound to close and the targets of the suture point forces.

The virtual plane (paper, "Virtual suturing") contains the closure line (the resection's
longest axial direction, unit ``along``) and the outward normal of the resected area
(``up``, made orthogonal to ``along``); ``across = along x up`` is its normal and splits the
wound into two sides (+1, -1).

Targets of one ring (the border ring Pv or the halfway ring Phw): the ring points with the
smallest and largest coordinate along the closure line are its ends; they split the ring into
two chains, one on each side. Each point's target lies on the plane. Its coordinate along the
closure line is not its own projection but is corrected for the length of the wall: the point's
fraction ``s`` of its chain's arc length, mapped onto the segment between the ends, so a
longer and a shorter wall are spread evenly over the same closure and matching points of the
two walls meet. Its height (along ``up``) is the mean of its own projected height and that of
the opposite chain at the same ``s`` (the nearest target of the opposite side), so both
sides share one target and the closed surface is smooth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class WoundError(ValueError):
    """The wound description cannot be sutured (too few points, degenerate closure line)."""

    code = "unsuturable_wound"


@dataclass(frozen=True)
class SuturePlane:
    """The virtual plane: ``origin`` (3,) m, orthonormal ``along``, ``up``, ``across``."""

    origin: np.ndarray
    along: np.ndarray
    up: np.ndarray
    across: np.ndarray

    def coordinates(self, points: np.ndarray) -> np.ndarray:
        """(P, 3) (along, up, across) coordinates of ``points`` (P, 3), m."""
        r = np.atleast_2d(points) - self.origin
        return np.stack([r @ self.along, r @ self.up, r @ self.across], axis=1)

    def points(self, coords: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`coordinates`."""
        c = np.atleast_2d(coords)
        basis = np.stack([self.along, self.up, self.across])
        return self.origin + c @ basis

    def side(self, points: np.ndarray, tolerance: float = 0.0) -> np.ndarray:
        """(P,) int: +1 or -1 by the sign of the across coordinate, 0 within ``tolerance``."""
        a = self.coordinates(points)[:, 2]
        return np.where(a > tolerance, 1, np.where(a < -tolerance, -1, 0))


def suture_plane(closure: np.ndarray, normal: np.ndarray) -> SuturePlane:
    """The plane through the closure line ``closure`` (2, 3) m containing ``normal`` (3,)."""
    closure = np.asarray(closure, dtype=float)
    if closure.shape != (2, 3):
        raise WoundError(f"the closure line needs two end points (2, 3), got {closure.shape}")
    along = closure[1] - closure[0]
    length = np.linalg.norm(along)
    if not np.isfinite(length) or length <= 0:
        raise WoundError("the closure line has zero length")
    along = along / length
    up = np.asarray(normal, dtype=float)
    up = up - (up @ along) * along
    if np.linalg.norm(up) < 1e-9:
        raise WoundError("the area normal is parallel to the closure line")
    up = up / np.linalg.norm(up)
    return SuturePlane(closure.mean(axis=0), along, up, np.cross(along, up))


@dataclass(frozen=True)
class RingTargets:
    """Targets of one ring: ``targets`` (n, 3) m, ``side`` (n,) int (+1, -1; 0 at the two
    ends), ``s`` (n,) fraction of the chain's arc length from the first end."""

    targets: np.ndarray
    side: np.ndarray
    s: np.ndarray


def _chain_fraction(points: np.ndarray) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    return arc / arc[-1] if arc[-1] > 0 else np.linspace(0.0, 1.0, len(points))


def ring_targets(ring: np.ndarray, plane: SuturePlane) -> RingTargets:
    """Targets on ``plane`` for the ordered closed ring ``ring`` (n, 3) m (see module doc)."""
    ring = np.asarray(ring, dtype=float)
    n = len(ring)
    if ring.ndim != 2 or ring.shape[1] != 3 or n < 4:
        raise WoundError(f"a ring needs at least 4 points (n, 3), got shape {ring.shape}")
    c = plane.coordinates(ring)
    i0, i1 = int(np.argmin(c[:, 0])), int(np.argmax(c[:, 0]))
    forward = (i0 + np.arange(((i1 - i0) % n) + 1)) % n
    backward = (i0 - np.arange(((i0 - i1) % n) + 1)) % n
    if len(forward) < 3 or len(backward) < 3:
        raise WoundError("the ring has no points between its two ends on one side")
    a0, a1 = c[i0, 0], c[i1, 0]
    chains = []
    for idx in (forward, backward):
        s = _chain_fraction(ring[idx])
        chains.append((idx, s, c[idx, 1]))
    targets = np.empty((n, 3))
    side = np.zeros(n, dtype=np.int64)
    frac = np.zeros(n)
    for k, (idx, s, h) in enumerate(chains):
        _, s_o, h_o = chains[1 - k]
        height = 0.5 * (h + np.interp(s, s_o, h_o))
        coords = np.stack([a0 + s * (a1 - a0), height, np.zeros_like(s)], axis=1)
        targets[idx] = plane.points(coords)
        frac[idx] = s
        inner = idx[1:-1]
        sign = 1 if np.mean(c[inner, 2]) > 0 else -1
        side[inner] = sign
    if side[chains[0][0][1:-1]][0] == side[chains[1][0][1:-1]][0]:
        raise WoundError(
            "the wound's two edges lie on the same side of the plane they are pulled to, so "
            "they cannot be pulled together: move the halfway vertices back towards the "
            "delineated area or reset them"
        )
    return RingTargets(targets, side, frac)
