"""Tongue maneuvers before and after surgery (paper, "Patient case" and Figure 10).

A :class:`Maneuver` is a named tongue-tip target, given as a displacement of the tip from its
rest position (the pre-op model's quasi-static equilibrium under gravity, no muscle active).
The pipeline:

1. :func:`activation_patterns`: inverse simulation on the pre-op model (every bundle
   controlled, :func:`sim.inverse.tongue.tongue_inverse`) finds each maneuver's excitations.
2. :func:`tip_travel`: the same excitations drive a forward (quasi-static) simulation of any
   model variant: the pre-op model, the post-op model without fibrosis, and the post-op model
   with fibrosis of a given extent and stiffness factor (:func:`with_fibrosis`).
3. The travelled distance of a variant in a maneuver is how far its tip moves in the
   maneuver's direction (the pre-op target's, from the pre-op rest tip), from its own rest
   tip (gravity only, same fibrosis) to its equilibrium under the maneuver's excitations, m:
   the paper measured "the maximum distance of the tongue tip ... in the pre-determined
   directions" (Figure 10). The straight-line displacement and the deviation off the
   direction are kept beside it (:class:`TipTravel`). :func:`asymmetry` compares the left
   and right maneuvers.

:func:`run_maneuvers` does all of it, with the solves that don't need each other's results
side by side (:mod:`sim.tasks`): the inverse solves (a mirrored maneuver waits for its twin),
then the forward solves (each waits only for the solve it is warm-started from).

Variants are named ``preop``, ``postop`` (no fibrosis) and ``<extent mm>mm_x<factor>``,
e.g. ``7mm_x6`` (:attr:`FibrosisVariant.name`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from sim.muscles.model import TongueModel
from sim.postop import PostopModel

MM = 1e-3

PREOP = "preop"
POSTOP = "postop"


class ManeuverError(ValueError):
    """Bad maneuver or fibrosis-variant definitions."""


@dataclass(frozen=True)
class Maneuver:
    """``name`` (e.g. ``"left"``) and ``tip_displacement`` (3,) m: the target of the tip
    relative to its rest position, in the model frame (+x posterior, +z up, y > 0 right)."""

    name: str
    tip_displacement: tuple[float, float, float]

    def __post_init__(self) -> None:
        d = np.asarray(self.tip_displacement, dtype=float)
        if not self.name or not isinstance(self.name, str):
            raise ManeuverError(f"a maneuver needs a name, got {self.name!r}")
        if d.shape != (3,) or not np.all(np.isfinite(d)):
            raise ManeuverError(
                f"maneuver {self.name!r}: tip displacement must be 3 finite numbers"
            )
        if not np.linalg.norm(d) > 0:
            raise ManeuverError(f"maneuver {self.name!r}: tip displacement must not be zero")
        object.__setattr__(self, "tip_displacement", tuple(float(v) for v in d))

    @property
    def displacement(self) -> np.ndarray:
        return np.asarray(self.tip_displacement)


@dataclass(frozen=True)
class FibrosisVariant:
    """Fibrosis of ``extent`` m around the sutured wound, stiffness x ``factor``; extent 0 is
    the post-op model without fibrosis."""

    extent: float
    factor: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.extent) and self.extent >= 0):
            raise ManeuverError(f"fibrosis extent must be >= 0 mm, got {self.extent / MM!r} mm")
        if not (np.isfinite(self.factor) and self.factor >= 1):
            raise ManeuverError(f"fibrosis stiffness factor must be >= 1, got {self.factor!r}")

    @property
    def name(self) -> str:
        if self.extent == 0 or self.factor == 1:
            return POSTOP
        return f"{self.extent / MM:g}mm_x{self.factor:g}"


@dataclass(frozen=True)
class ActivationPattern:
    """A maneuver's excitations from inverse simulation on the pre-op model.

    ``excitations``: bundle -> value in [0, 1]; ``rest_tip``/``target``/``tip`` (3,) m: the
    pre-op rest tip, the target and the tip reached; ``residual`` m; ``status`` of the inverse
    solve (``"reached"``, ``"unreachable"``, ``"iteration limit"``); ``iterations``, ``seconds``.
    ``positions`` (N, 3) m: the pre-op equilibrium (a warm start for other models; not
    serialised).
    """

    maneuver: str
    excitations: dict[str, float]
    rest_tip: np.ndarray
    target: np.ndarray
    tip: np.ndarray
    residual: float
    status: str
    iterations: int
    seconds: float
    positions: np.ndarray | None = field(default=None, repr=False, compare=False)

    def to_json(self) -> dict:
        return {
            "excitations": {k: float(v) for k, v in self.excitations.items()},
            "rest_tip_mm": (self.rest_tip / MM).tolist(),
            "target_mm": (self.target / MM).tolist(),
            "tip_mm": (self.tip / MM).tolist(),
            "residual_mm": float(self.residual / MM),
            "status": self.status,
            "iterations": int(self.iterations),
            "seconds": float(self.seconds),
        }


@dataclass(frozen=True)
class TipTravel:
    """One maneuver on one variant: ``rest_tip`` and ``tip`` (3,) m; ``distance`` m, the
    travelled distance: the displacement ``tip - rest_tip`` along the maneuver's direction
    (the pre-op target's; negative when the tip went the other way), as the paper measured
    its Figure 10; ``straight_line`` m, the length of that displacement; ``off`` m, its part
    off the direction (the tip's deviation: a tip that moves crooked is displaced further
    than it travels in the maneuver's direction); Newton ``iterations`` of the forward
    solve."""

    maneuver: str
    variant: str
    rest_tip: np.ndarray
    tip: np.ndarray
    distance: float
    straight_line: float
    off: float
    iterations: int

    @staticmethod
    def of(pattern: ActivationPattern, variant: str, rest_tip, tip, iterations: int) -> TipTravel:
        """Raises :class:`ManeuverError` when the pattern has no direction (its target is its
        rest tip)."""
        d = np.asarray(tip, dtype=float) - np.asarray(rest_tip, dtype=float)
        direction = np.asarray(pattern.target, dtype=float) - pattern.rest_tip
        n = float(np.linalg.norm(direction))
        if not n > 0:
            raise ManeuverError(
                f"maneuver {pattern.maneuver!r} has no direction: its target is its rest tip"
            )
        unit = direction / n
        along = float(d @ unit)
        return TipTravel(
            pattern.maneuver,
            variant,
            rest_tip,
            tip,
            along,
            float(np.linalg.norm(d)),
            float(np.linalg.norm(d - along * unit)),
            iterations,
        )

    def to_json(self) -> dict:
        return {
            "rest_tip_mm": (self.rest_tip / MM).tolist(),
            "tip_mm": (self.tip / MM).tolist(),
            "travelled_distance_mm": float(self.distance / MM),
            "straight_line_mm": float(self.straight_line / MM),
            "off_direction_mm": float(self.off / MM),
            "iterations": int(self.iterations),
        }


@dataclass(frozen=True)
class ManeuverResult:
    """All maneuvers on all variants: ``patterns`` (one per maneuver, in order),
    ``travel`` (every maneuver x variant), ``variants`` (names in order, ``preop`` first),
    ``seconds``: ``{"inverse": s, "forward": s}``."""

    patterns: tuple[ActivationPattern, ...]
    travel: tuple[TipTravel, ...]
    variants: tuple[str, ...]
    seconds: dict[str, float]

    @property
    def maneuvers(self) -> tuple[str, ...]:
        return tuple(p.maneuver for p in self.patterns)

    def distance(self, maneuver: str, variant: str) -> float:
        """Travelled distance in the maneuver's direction, m."""
        for t in self.travel:
            if t.maneuver == maneuver and t.variant == variant:
                return t.distance
        raise KeyError(f"no result for maneuver {maneuver!r} on variant {variant!r}")

    def distances_mm(self) -> dict[str, dict[str, float]]:
        """maneuver -> variant -> travelled distance in the maneuver's direction, mm (the
        paper's Figure 10)."""
        return self._mm("distance")

    def straight_lines_mm(self) -> dict[str, dict[str, float]]:
        """maneuver -> variant -> the length of the tip's displacement, mm."""
        return self._mm("straight_line")

    def deviations_mm(self) -> dict[str, dict[str, float]]:
        """maneuver -> variant -> the tip's deviation off the maneuver's direction, mm."""
        return self._mm("off")

    def _mm(self, quantity: str) -> dict[str, dict[str, float]]:
        got = {(t.maneuver, t.variant): getattr(t, quantity) for t in self.travel}
        return {m: {v: float(got[m, v] / MM) for v in self.variants} for m in self.maneuvers}

    def to_json(self) -> dict:
        return {
            "maneuvers": self.distances_mm(),
            "asymmetry": asymmetry(self.distances_mm()),
            "patterns": {p.maneuver: p.to_json() for p in self.patterns},
            "travel": {
                m: {t.variant: t.to_json() for t in self.travel if t.maneuver == m}
                for m in self.maneuvers
            },
            "variants": list(self.variants),
        }


Progress = Callable[..., None]


def _no_progress(fraction: float, message: str = "", frame=None) -> None:
    return None


def with_fibrosis(postop: PostopModel, variant: FibrosisVariant) -> PostopModel:
    """The post-op model with fibrosis replaced: elements whose centroid lies within
    ``variant.extent`` of the sutured wound, stiffness x ``variant.factor`` (same mesh and
    muscles; the rule of :func:`sim.postop.build_postop`)."""
    flags = (
        postop.scar_distance <= variant.extent
        if variant.extent > 0
        else np.zeros_like(postop.scar_distance, dtype=bool)
    )
    return replace(
        postop,
        fibrosis=flags,
        fibrosis_extent=float(variant.extent),
        fibrosis_factor=float(variant.factor),
    )


def equilibrium(
    tongue: TongueModel,
    excitation: np.ndarray,
    fibrosis_scale: np.ndarray | None = None,
    start: np.ndarray | None = None,
    gravity: bool = True,
):
    """Quasi-static equilibrium under gravity (unless ``gravity`` is False) of ``tongue`` at
    bundle excitations (B,), with the elements' stiffness also multiplied by
    ``fibrosis_scale`` (E,) if given. ``start`` (N, 3) m: initial positions. Returns a
    :class:`sim.fem.static.StaticResult`; raises :class:`sim.muscles.model.MuscleSolveError`
    when none is found."""
    from sim.fem.loads import Loads
    from sim.fem.static import StaticSolveError, solve_static
    from sim.muscles.model import MuscleSolveError, fe_model

    u = np.asarray(excitation, dtype=float)
    fe = fe_model(tongue, u, gravity=gravity)
    if fibrosis_scale is not None:
        fe = fe.with_stiffness_scale(fe.scale * np.asarray(fibrosis_scale, dtype=float))
    terms = (tongue.strings.with_excitation(u),) if u[tongue.strings.strings.bundle].any() else ()
    try:
        return solve_static(fe, Loads(forces=terms), x0=start)
    except StaticSolveError as exc:
        active = {n: round(float(v), 3) for n, v in zip(tongue.bundle_names, u, strict=True) if v}
        raise MuscleSolveError(
            f"no equilibrium for excitations {active or 'none'}"
            f"{' with fibrosis' if fibrosis_scale is not None else ''}: {exc}"
        ) from exc


def rest_tip(tongue: TongueModel, fibrosis_scale: np.ndarray | None = None, gravity: bool = True):
    """(tip (3,) m, positions (N, 3) m) of the model at rest under gravity; without it
    (``gravity=False``) the mesh's own shape, the stress-free state with no load and no
    muscle active (the solve ends at once)."""
    res = equilibrium(tongue, np.zeros(len(tongue.bundle_names)), fibrosis_scale, gravity=gravity)
    return tongue.tip_position(res.x), res.x


def activation_patterns(
    preop: TongueModel,
    maneuvers: Sequence[Maneuver],
    progress: Progress = _no_progress,
    inverse_options=None,
    rest: tuple[np.ndarray, np.ndarray] | None = None,
    workers: int | None = None,
) -> tuple[ActivationPattern, ...]:
    """Each maneuver's excitations by inverse simulation on ``preop`` (every bundle
    controlled). ``progress(fraction, message)`` is called as each solve finishes. ``rest``:
    the pre-op (rest tip, rest positions) if known (:func:`rest_tip`). A maneuver that mirrors
    an earlier one about y = 0 starts from that one's mirrored excitations, so it waits for
    it; the others run side by side (``workers``: :func:`sim.tasks.run_tasks`)."""
    from sim.tasks import Task, run_tasks

    check_maneuvers(maneuvers)
    tip0, x0 = rest if rest is not None else rest_tip(preop)

    def solve(m: Maneuver, mirrored: ActivationPattern | None) -> ActivationPattern:
        from sim.inverse import ForwardSolveError
        from sim.inverse.tongue import tongue_inverse

        target = tip0 + m.displacement
        initial = None if mirrored is None else _mirrored(mirrored.excitations, preop.bundle_names)
        try:
            res = tongue_inverse(
                preop, target[None], start=x0, initial=initial, options=inverse_options
            )
        except ForwardSolveError:
            if initial is None:
                raise
            # the mirrored start has no equilibrium of its own: start from rest instead
            res = tongue_inverse(preop, target[None], start=x0, options=inverse_options)
        return ActivationPattern(
            maneuver=m.name,
            excitations=dict(res.excitations),
            rest_tip=tip0,
            target=target,
            tip=res.positions[0].copy(),
            residual=float(res.residual),
            status=res.status,
            iterations=int(res.iterations),
            seconds=float(res.seconds),
            positions=None if res.state is None else np.asarray(res.state.x),
        )

    tasks = []
    for i, m in enumerate(maneuvers):
        j = _mirror_index(m, maneuvers[:i])
        tasks.append(
            Task(
                i,
                lambda needs, m=m, j=j: solve(m, None if j is None else needs[j]),
                after=() if j is None else (j,),
            )
        )
    finished = []

    def done(task: Task, pattern: ActivationPattern) -> None:
        finished.append(pattern.maneuver)
        progress(len(finished) / len(maneuvers), f"inverse simulation: {pattern.maneuver} done")

    progress(0.0, f"inverse simulation of {len(maneuvers)} maneuvers")
    results = run_tasks(tasks, done, workers)
    return tuple(results[i] for i in range(len(maneuvers)))


def _mirror_index(maneuver: Maneuver, solved: Sequence[Maneuver]) -> int | None:
    """The index in ``solved`` of a maneuver whose displacement is this one's mirrored about
    the mid-sagittal plane y = 0 (the tongue is symmetric), else None."""
    mirror = maneuver.displacement * np.array([1.0, -1.0, 1.0])
    for i, m in enumerate(solved):
        if np.allclose(m.displacement, mirror, rtol=0, atol=1e-9):
            return i
    return None


def _mirrored(excitations: Mapping[str, float], bundles: Sequence[str]) -> dict[str, float]:
    """Starting excitations for an inverse solve: ``excitations`` with left and right
    bundles swapped (those whose twin is among ``bundles``)."""
    swap = {"_L": "_R", "_R": "_L"}
    out = {}
    for name, value in excitations.items():
        twin = name[:-2] + swap[name[-2:]] if name[-2:] in swap else name
        if twin in bundles:
            out[twin] = value
    return out


def tip_travel(
    tongue: TongueModel,
    pattern: ActivationPattern,
    variant: str,
    fibrosis_scale: np.ndarray | None = None,
    rest: tuple[np.ndarray, np.ndarray] | None = None,
    start: np.ndarray | None = None,
    gravity: bool = True,
) -> tuple[TipTravel, np.ndarray]:
    """The tip's travel (:class:`TipTravel`) on ``tongue`` (with ``fibrosis_scale`` (E,), if any)
    under the pattern's excitations, and the equilibrium positions (N, 3) m. ``rest``: the
    variant's (rest tip, rest positions) if already known (:func:`rest_tip`). The forward
    solve starts from ``start`` (a guess near the solution, e.g. a similar variant's
    equilibrium) and, should that fail, from the rest positions. ``gravity=False``: rest and
    maneuver without gravity (``rest`` then the rest without it)."""
    tip0, x0 = rest if rest is not None else rest_tip(tongue, fibrosis_scale, gravity)
    u = tongue.excitation_vector(pattern.excitations)
    res = _solve_from(tongue, u, fibrosis_scale, start, x0, gravity)
    tip = tongue.tip_position(res.x)
    return TipTravel.of(pattern, variant, tip0, tip, res.iterations), res.x


def _solve_from(tongue, u, fibrosis_scale, guess, fallback, gravity=True):
    """Equilibrium from ``guess`` if given and it converges, else from ``fallback``."""
    from sim.muscles.model import MuscleSolveError

    if guess is not None:
        try:
            return equilibrium(tongue, u, fibrosis_scale, start=guess, gravity=gravity)
        except MuscleSolveError:
            pass
    return equilibrium(tongue, u, fibrosis_scale, start=fallback, gravity=gravity)


def transferred_positions(
    source: TongueModel, source_x: np.ndarray, target: TongueModel
) -> np.ndarray:
    """(N, 3) m: nodal positions of ``target`` carrying the displacement field of ``source``
    at positions ``source_x`` (trilinear inside the source's elements, inverse-distance
    weighted over the 4 nearest source nodes outside them); fixed nodes stay at rest. A warm
    start for solving a similar model (e.g. the post-op model from the pre-op solution)."""
    from scipy.spatial import cKDTree

    src_mesh, dst_nodes = source.mesh, np.asarray(target.mesh.nodes)
    displacement = np.asarray(source_x) - src_mesh.nodes
    emb = source.voxel.embed(dst_nodes)
    d = np.einsum("pk,pkd->pd", emb.weights, displacement[src_mesh.hexes[emb.element]])
    outside = emb.weights.min(axis=1) < -1e-9
    if outside.any():
        dist, idx = cKDTree(src_mesh.nodes).query(dst_nodes[outside], k=4)
        w = 1.0 / np.maximum(dist, 1e-12)
        d[outside] = np.einsum("pk,pkd->pd", w / w.sum(axis=1, keepdims=True), displacement[idx])
    out = dst_nodes + d
    fixed = target.mesh.fixed
    out[fixed] = dst_nodes[fixed]
    return out


def run_maneuvers(
    preop: TongueModel,
    postop: PostopModel | None,
    maneuvers: Sequence[Maneuver],
    variants: Sequence[FibrosisVariant],
    progress: Progress = _no_progress,
    inverse_options=None,
    workers: int | None = None,
) -> ManeuverResult:
    """The whole maneuver evaluation: activation patterns on ``preop``, then forward
    simulations on ``preop`` and on ``postop`` with each fibrosis variant (``postop`` None:
    the pre-op model only). ``progress(fraction, message)`` in [0, 1]. Solves that don't
    need each other's results run side by side (``workers``: :func:`sim.tasks.run_tasks`;
    the results are the same whatever order they finish in)."""
    import time

    variants = tuple(variants) if postop is not None else ()
    check_variants(variants)
    names = [PREOP] + [v.name for v in variants]
    n_inv = len(maneuvers)
    n_fwd = len(maneuvers) * len(variants) + len(variants)
    total = 3 * n_inv + n_fwd + 1  # an inverse solve costs ~3 forward solves

    def part(lo: float, hi: float) -> Progress:
        return lambda f, msg="", frame=None: progress((lo + (hi - lo) * f) / total, msg)

    t0 = time.perf_counter()
    progress(0.0, "pre-op model at rest")
    preop_rest = rest_tip(preop)
    patterns = activation_patterns(
        preop, maneuvers, part(0, 3 * n_inv), inverse_options, preop_rest, workers
    )
    t1 = time.perf_counter()
    travel = [TipTravel.of(p, PREOP, p.rest_tip, p.tip, p.iterations) for p in patterns]
    if variants:
        travel += _forward_travel(
            preop, preop_rest[1], postop, patterns, variants, part(3 * n_inv, total), workers
        )
    order = {name: i for i, name in enumerate(names)}
    travel.sort(key=lambda t: order[t.variant])
    progress(1.0, "maneuvers done")
    return ManeuverResult(
        tuple(patterns),
        tuple(travel),
        tuple(names),
        {"inverse": t1 - t0, "forward": time.perf_counter() - t1},
    )


def _forward_travel(
    preop: TongueModel,
    preop_rest_x: np.ndarray,
    postop: PostopModel,
    patterns: Sequence[ActivationPattern],
    variants: Sequence[FibrosisVariant],
    progress: Progress,
    workers: int | None,
) -> list[TipTravel]:
    """Every pattern's :class:`TipTravel` on every post-op variant, listed variant by variant
    (no fibrosis first, then by extent and factor) and pattern by pattern.

    Warm starts: a variant with no softer one (the one without fibrosis) starts its rest
    solve from the pre-op rest state carried over to the post-op mesh, and each maneuver from
    its own rest state plus the pre-op solution's displacement from the pre-op rest state,
    carried over likewise (the rest states differ: the post-op tongue sags differently); every
    other variant starts each solve from the same solve on the same extent's next softer
    variant (:func:`_softer`). A solve waits only for the solves it starts from."""
    from sim.tasks import Task, run_tasks

    tongue = postop.tongue
    _ = tongue.discretization  # built once here, not by two solves at once
    ordered = sorted(variants, key=lambda v: (v.extent > 0, v.extent, v.factor))
    carried = transferred_positions(preop, preop_rest_x, tongue)
    carried_moves = [
        None if p.positions is None else transferred_positions(preop, p.positions, tongue)
        for p in patterns
    ]
    zero = np.zeros(len(tongue.bundle_names))
    tasks = []
    for k, v in enumerate(ordered):
        model = with_fibrosis(postop, v)
        scale = model.fibrosis_scale() if model.fibrosis_count else None
        parent = _softer(v, ordered[:k])

        def at_rest(needs, scale=scale, parent=parent):
            guess = carried if parent is None else needs[("rest", parent)][1]
            x = _solve_from(tongue, zero, scale, guess, None).x
            return tongue.tip_position(x), x

        tasks.append(Task(("rest", v), at_rest, () if parent is None else (("rest", parent),)))
        for i, p in enumerate(patterns):

            def move(needs, v=v, i=i, p=p, scale=scale, parent=parent):
                rest = needs[("rest", v)]
                if parent is not None:
                    guess = needs[("move", parent, i)][1]
                elif carried_moves[i] is not None:
                    guess = rest[1] + (carried_moves[i] - carried)
                else:
                    guess = None
                return tip_travel(tongue, p, v.name, scale, rest, start=guess)

            after = (("rest", v),) + (() if parent is None else (("move", parent, i),))
            tasks.append(Task(("move", v, i), move, after))
    finished = []

    def done(task: Task, result) -> None:
        finished.append(task.key)
        what = "at rest" if task.key[0] == "rest" else result[0].maneuver
        progress(len(finished) / len(tasks), f"forward simulation: {task.key[1].name}, {what} done")

    results = run_tasks(tasks, done, workers)
    return [results[("move", v, i)][0] for v in ordered for i in range(len(patterns))]


def _softer(v: FibrosisVariant, solved: Sequence[FibrosisVariant]) -> FibrosisVariant | None:
    """The solved variant to warm-start ``v`` from: the same extent's stiffest one softer than
    ``v``, else the variant without fibrosis; None for that variant itself."""
    if v.name == POSTOP:
        return None
    same = [s for s in solved if s.extent == v.extent and s.factor < v.factor]
    if same:
        return max(same, key=lambda s: s.factor)
    return next((s for s in solved if s.name == POSTOP), None)


def check_maneuvers(maneuvers: Sequence[Maneuver]) -> None:
    if not maneuvers:
        raise ManeuverError("give at least one maneuver")
    twice = _repeated([m.name for m in maneuvers])
    if twice:
        raise ManeuverError(f"maneuver names repeat: {', '.join(twice)}")


def _repeated(names: list[str]) -> list[str]:
    """The names that occur more than once, in order of first occurrence."""
    return [n for n, k in Counter(names).items() if k > 1]


def check_variants(variants: Sequence[FibrosisVariant]) -> None:
    """Raises :class:`ManeuverError` when two variants (or one and the pre-op model) share
    a name."""
    twice = _repeated([PREOP] + [v.name for v in variants])
    if twice:
        raise ManeuverError(
            f"fibrosis variants repeat a name: {', '.join(twice)} (a variant is named by its "
            "extent in mm and its factor, to 6 significant digits each: 7 and 7.0000001 mm "
            "share a name)"
        )


def asymmetry(distances_mm: Mapping[str, Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """Per variant, the left and right maneuvers' travelled distances (mm) and left minus
    right; empty without both a ``left`` and a ``right`` maneuver."""
    if "left" not in distances_mm or "right" not in distances_mm:
        return {}
    left, right = distances_mm["left"], distances_mm["right"]
    return {
        v: {
            "left_mm": float(left[v]),
            "right_mm": float(right[v]),
            "left_minus_right_mm": float(left[v] - right[v]),
        }
        for v in left
        if v in right
    }
