"""String muscles: the reference model's fibre segments as ArtiSynth runs them.

Every segment pulls its two end points together with the length-independent force
``u * max_force`` (ArtiSynth's ``ConstantAxialMuscle``), ``u`` the bundle's excitation. The
force is conservative: with ``T = u * max_force`` the potential is ``T * L`` (L the segment
length), the force on end ``a`` is ``T (p_b - p_a) / L`` and the stiffness K = -df/dx of a
segment is ``S = T / L (I - e e^T)`` in the 2x2 block pattern ``[[S, -S], [-S, S]]``.

Force distribution (ArtiSynth ``HexTongueDemo.setVolumeDepMaxForce``, ``scaleByFascicle``):
each segment first gets ``F_b * v``, with ``F_b`` the bundle force and ``v`` the total volume of
the bundle's elements that contain both end nodes (if none: the mean volume of the bundle's
elements around the first end node, or around the second if the first has none); then all
segments of the bundle are scaled by one factor so that the sum over fascicles (a fibre chain)
of each fascicle's largest segment force equals ``F_b``.

:class:`StringMuscles` is geometry in space, independent of any mesh (points, which of them are
fixed, segments and their forces); :func:`bind_strings` attaches it to a hex mesh (tissue
points follow the mesh: a reference node, or trilinear weights in a voxel element), and the
bound value with an excitation per bundle gives :class:`StringForces`, whose
``forces(x)`` returns the nodal forces and their stiffness for the solver.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from sim.fem.loads import add_rows
from sim.reference import MuscleBundle, ReferenceModel, hex_volumes


@dataclass(frozen=True)
class StringMuscles:
    """String-muscle geometry. ``points`` (P, 3) m; ``fixed`` (P,) bool (fixed points, e.g. the
    styloid processes, never move); ``segments`` (S, 2) int into ``points``; ``bundle`` (S,)
    int into ``bundle_names``; ``fascicle`` (S,) int, a global fibre-chain id;
    ``max_force`` (S,) float, N, the segment force at full excitation."""

    points: np.ndarray
    fixed: np.ndarray
    segments: np.ndarray
    bundle: np.ndarray
    fascicle: np.ndarray
    max_force: np.ndarray
    bundle_names: tuple[str, ...]

    def segment_lengths(self, points: np.ndarray | None = None) -> np.ndarray:
        p = self.points if points is None else points
        return np.linalg.norm(p[self.segments[:, 1]] - p[self.segments[:, 0]], axis=1)

    def of_bundles(self, names) -> StringMuscles:
        """Only the segments of the named bundles (points are kept as they are)."""
        idx = []
        for n in names:
            if n not in self.bundle_names:
                raise KeyError(f"no string bundle {n!r} in {self.bundle_names}")
            idx.append(self.bundle_names.index(n))
        keep = np.isin(self.bundle, idx)
        return StringMuscles(
            self.points,
            self.fixed,
            self.segments[keep],
            self.bundle[keep],
            self.fascicle[keep],
            self.max_force[keep],
            self.bundle_names,
        )

    def fascicle_force_sum(self) -> np.ndarray:
        """(B,) float, N: per bundle, the sum over its fascicles of the largest segment
        force (equals the bundle force by construction)."""
        out = np.zeros(len(self.bundle_names))
        for fa in np.unique(self.fascicle):
            on = self.fascicle == fa
            out[self.bundle[on][0]] += self.max_force[on].max()
        return out

    def work_capacity(self) -> np.ndarray:
        """(B,) float, J per unit strain: per bundle, sum of segment force x rest length (the
        work the bundle does at full excitation when every segment shortens by the same
        strain)."""
        return np.bincount(
            self.bundle, self.max_force * self.segment_lengths(), minlength=len(self.bundle_names)
        )


def segment_volumes(ref: ReferenceModel, bundle: MuscleBundle) -> np.ndarray:
    """(s,) float, m^3: the bordering bundle-element volume of each segment of ``bundle``
    (see the module docstring)."""
    vol = hex_volumes(ref.nodes, ref.hexes)
    elems = bundle.elements
    node_elems: dict[int, set[int]] = {}
    for e in elems:
        for n in ref.hexes[e]:
            node_elems.setdefault(int(n), set()).add(int(e))
    out = []
    for a, b in bundle.segments:
        ea, eb = node_elems.get(int(a), set()), node_elems.get(int(b), set())
        both = ea & eb
        if both:
            out.append(vol[list(both)].sum())
        elif ea or eb:
            out.append(vol[list(ea or eb)].mean())
        else:
            raise ValueError(
                f"bundle {bundle.name}: segment ({a}, {b}) touches none of its elements"
            )
    return np.asarray(out)


def reference_string_muscles(ref: ReferenceModel, names=None) -> StringMuscles:
    """The fibres of the reference bundles ``names`` (default: all) with ArtiSynth's force
    distribution. Points are the reference nodes (``ref.nodes``; the styloid points are
    fixed)."""
    bundles = ref.muscles if names is None else tuple(ref.muscle(n) for n in names)
    seg, bun, fas, force = [], [], [], []
    fascicle_id = 0
    all_names = tuple(m.name for m in ref.muscles)
    for m in bundles:
        b = all_names.index(m.name)
        raw = m.max_force * segment_volumes(ref, m)
        chains = np.repeat(np.arange(len(m.fibres)), [len(f) - 1 for f in m.fibres])
        fascicle_max = np.array([raw[chains == c].max() for c in range(len(m.fibres))])
        scale = m.max_force / fascicle_max.sum()
        seg.append(m.segments)
        bun.append(np.full(len(raw), b, dtype=np.int64))
        fas.append(chains + fascicle_id)
        force.append(raw * scale)
        fascicle_id += len(m.fibres)
    fixed = np.zeros(len(ref.nodes), dtype=bool)
    fixed[list(ref.styloid_nodes.values())] = True
    return StringMuscles(
        points=ref.nodes,
        fixed=fixed,
        segments=np.concatenate(seg),
        bundle=np.concatenate(bun),
        fascicle=np.concatenate(fas),
        max_force=np.concatenate(force),
        bundle_names=all_names,
    )


@dataclass(frozen=True)
class BoundStrings:
    """String muscles attached to a mesh of ``node_count`` nodes: point ``p`` is at
    ``sum_k weights[p, k] * x[nodes[p, k]] + offset[p]``. Fixed points have zero weights and
    their position in ``offset``. ``nodes``/``weights`` (P, K); ``offset`` (P, 3)."""

    strings: StringMuscles
    nodes: np.ndarray
    weights: np.ndarray
    offset: np.ndarray
    node_count: int

    def positions(self, x: np.ndarray) -> np.ndarray:
        """(P, 3) point positions for nodal positions ``x`` (N, 3)."""
        return np.einsum("pk,pkd->pd", self.weights, x[self.nodes]) + self.offset

    def with_excitation(self, excitation: np.ndarray) -> StringForces:
        """Forces at bundle excitations ``excitation`` (B,) in [0, 1]."""
        e = np.asarray(excitation, dtype=float)
        if e.shape != (len(self.strings.bundle_names),):
            raise ValueError(
                f"excitation must have shape ({len(self.strings.bundle_names)},), got {e.shape}"
            )
        return StringForces(self, e[self.strings.bundle] * self.strings.max_force)

    def unit_forces(self, x: np.ndarray) -> np.ndarray:
        """(B, N, 3) float, N: nodal force of each bundle at full excitation, at ``x``."""
        B = len(self.strings.bundle_names)
        out = np.zeros((B, self.node_count, 3))
        for b in np.unique(self.strings.bundle):
            tension = np.where(self.strings.bundle == b, self.strings.max_force, 0.0)
            out[b] = StringForces(self, tension).forces(x)[0]
        return out


def bind_strings(
    strings: StringMuscles,
    node_of_point: np.ndarray | None = None,
    embedding=None,
    hexes: np.ndarray | None = None,
    node_count: int | None = None,
) -> BoundStrings:
    """Attach ``strings`` to a mesh.

    Either ``node_of_point`` (P,) int (a mesh node per point; -1 for fixed points) -- the
    reference model, whose points are its nodes -- or ``embedding`` (an
    :class:`~sim.hexmesh.EmbeddedPoints` of the non-fixed points, in order) with the mesh's
    ``hexes``. ``node_count``: number of mesh nodes.
    """
    P = len(strings.points)
    free = np.flatnonzero(~strings.fixed)
    if node_of_point is not None:
        nodes = np.zeros((P, 1), dtype=np.int64)
        weights = np.zeros((P, 1))
        nodes[free, 0] = np.asarray(node_of_point)[free]
        weights[free, 0] = 1.0
    else:
        if embedding is None or hexes is None:
            raise ValueError("bind_strings needs node_of_point, or embedding with hexes")
        if len(embedding) != len(free):
            raise ValueError(
                f"embedding has {len(embedding)} points, the strings have {len(free)} free ones"
            )
        nodes = np.zeros((P, 8), dtype=np.int64)
        weights = np.zeros((P, 8))
        nodes[free] = embedding.node_indices(hexes)
        weights[free] = embedding.weights
    if node_count is None:
        raise ValueError("bind_strings needs node_count")
    offset = np.where(strings.fixed[:, None], strings.points, 0.0)
    return BoundStrings(strings, nodes, weights, offset, int(node_count))


@dataclass(frozen=True)
class StringForces:
    """String muscles at fixed segment tensions ``tension`` (S,) N: an extra force term for
    the solver (:class:`sim.fem.loads.ForceTerm`: ``forces(x) -> (f (N, 3), df/dx (3N, 3N)
    sparse)``)."""

    bound: BoundStrings
    tension: np.ndarray

    def _segments(self, x: np.ndarray):
        """At ``x``, for the segments under tension: (tension (s,), length (s,), unit direction
        a -> b (s, 3), both ends' nodes (s, 2K) and signed weights [w_a, -w_b] (s, 2K))."""
        bs = self.bound
        on = self.tension != 0
        seg = bs.strings.segments[on]
        p = bs.positions(x)
        d = p[seg[:, 1]] - p[seg[:, 0]]
        L = np.linalg.norm(d, axis=1)
        if np.any(L <= 0):
            raise ValueError("a string-muscle segment has zero length")
        ends = np.concatenate([bs.nodes[seg[:, 0]], bs.nodes[seg[:, 1]]], axis=1)
        w = np.concatenate([bs.weights[seg[:, 0]], -bs.weights[seg[:, 1]]], axis=1)
        return self.tension[on], L, d / L[:, None], ends, w

    def _nodal(self, T, e, ends, w) -> np.ndarray:
        # the force T e on end a, -T e on end b, times each node's weight
        return add_rows(ends, w[:, :, None] * (T[:, None] * e)[:, None, :], self.bound.node_count)

    def force(self, x: np.ndarray) -> np.ndarray:
        """Nodal forces (N, 3), N, alone (for residual evaluations)."""
        T, _, e, ends, w = self._segments(x)
        return self._nodal(T, e, ends, w)

    def forces(self, x: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
        """Nodal forces (N, 3), N, and their derivative df/dx = -K (module docstring)."""
        N = self.bound.node_count
        T, L, e, ends, w = self._segments(x)
        if T.size == 0:
            return np.zeros((N, 3)), sp.csr_matrix((3 * N, 3 * N))
        f = self._nodal(T, e, ends, w)
        # stiffness K = -df/dx: S = T/L (I - e e^T) between points [[S, -S], [-S, S]]
        S = (T / L)[:, None, None] * (np.eye(3)[None] - e[:, :, None] * e[:, None, :])
        ww = w[:, :, None] * w[:, None, :]  # (s, 2K, 2K)
        blocks = ww[:, :, :, None, None] * S[:, None, None, :, :]  # (s, 2K, 2K, 3, 3)
        rows = 3 * ends[:, :, None, None, None] + np.arange(3)[None, None, None, :, None]
        cols = 3 * ends[:, None, :, None, None] + np.arange(3)[None, None, None, None, :]
        rows = np.broadcast_to(rows, blocks.shape).ravel()
        cols = np.broadcast_to(cols, blocks.shape).ravel()
        K = sp.coo_matrix((blocks.ravel(), (rows, cols)), shape=(3 * N, 3 * N)).tocsr()
        return f, -K
