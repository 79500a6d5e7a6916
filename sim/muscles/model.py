"""The two muscle-driven tongue models as values, and the excitations that drive them.

- ``reference``: the Buchaillard hex mesh (740 elements) with every bundle as string muscles,
  ArtiSynth's force distribution, and activation stiffening.
- ``voxel``: a voxel hex mesh with Blemker element muscles resampled from the muscle field
  (maximum stress per bundle calibrated on the reference model's response, starting from
  equal work, :mod:`sim.muscles.calibration`); the
  styloglossus is a string muscle between points embedded in the voxel mesh and the fixed
  styloid points.

Excitations are a mapping name -> value in [0, 1]; a name is a group (``GGP``: both sides) or a
bundle (``GGP_L``). A bundle's excitation is the sum of its own value and its group's, clipped
to 1 (ArtiSynth adds exciter and bundle excitations). Activation stiffening (ArtiSynth's
``FemMuscleStiffener``): each element's Mooney-Rivlin coefficients and bulk modulus are scaled
by ``1 + 9 a``, ``a`` the summed excitation of the bundles in the element, clipped to [0, 1].

The element muscles' Blemker law is active only (:data:`FIBRE_LAW`, P1 = 0): the passive
tissue response is the Mooney-Rivlin material's, which Buchaillard et al. fitted for the whole
tongue, muscles included, and the reference model's strings carry no passive stress either.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from sim.fem.material import BlemkerParams
from sim.hexmesh import EmbeddedPoints, HexMesh
from sim.muscle_field import MuscleField
from sim.muscles.calibration import (
    CALIBRATION_PATH,
    calibrated_sigma_max,
    field_bundle_volumes,
    load_calibration,
)
from sim.muscles.elements import ElementMuscles, element_muscles
from sim.muscles.field import DEFAULT_SPACING, reference_muscle_field
from sim.muscles.strings import BoundStrings, bind_strings, reference_string_muscles
from sim.reference import GROUPS, load_reference
from sim.tongue import preop_surface, preop_voxel_mesh, reference_hexmesh
from sim.voxel import VoxelMesh

STRING_BUNDLES_VOXEL = ("STY_L", "STY_R")
"""Bundles that stay string muscles in the voxel model."""

STIFFENING_FACTOR = 9.0
"""Activation stiffening: stiffness x (1 + 9 a)."""


class ExcitationError(ValueError):
    """Excitations name an unknown muscle or a value outside [0, 1]."""


FIBRE_LAW = BlemkerParams(p1=0.0)
"""The Blemker law of the element muscles: active fibre stress only (no passive fibre
stress, P1 = 0). Blemker 2005's passive term (P1 = 0.05, scaled by each bundle's σmax as in
ArtiSynth) would add stiffness on top of a tissue law fitted with the muscles in it: 4-80 kPa
initial slope along stretched fibres against a shear modulus of about 2 kPa. With it, the
voxel tongue's tip sagged (-0.70, -3.76) mm (x, z) under gravity at 16 mm^3 against the
reference model's (-1.11, -4.63); without it, (-1.01, -4.89)."""


@dataclass(frozen=True)
class TongueModel:
    """A muscle-driven tongue.

    ``kind``: ``"reference"`` or ``"voxel"``. ``mesh``: the hex FE mesh (fixed nodes set).
    ``tip``: the tongue-tip point embedded in ``mesh``. ``bundle_names``: the 21 bundles;
    excitation vectors (B,) follow this order. ``fibres``: the element-muscle entries driven
    by the Blemker law (empty for the reference model) with ``sigma_max`` (B,) Pa per bundle.
    ``strings``: string muscles bound to the mesh. ``members`` (E, B) bool: which bundles each
    element belongs to (for activation stiffening). ``voxel``: the voxel mesh, if any.
    ``fibre_law``: the element muscles' Blemker constants (:data:`FIBRE_LAW`).
    """

    kind: str
    mesh: HexMesh
    tip: EmbeddedPoints
    bundle_names: tuple[str, ...]
    fibres: ElementMuscles
    sigma_max: np.ndarray
    strings: BoundStrings
    members: np.ndarray
    activation_stiffening: bool = True
    voxel: VoxelMesh | None = None
    fibre_law: BlemkerParams = FIBRE_LAW

    @property
    def discretization(self):
        """The mesh's precomputed FE data (:class:`sim.fem.assembly.Discretization`), built
        once per model value and shared by all its solves."""
        disc = self.__dict__.get("_discretization")
        if disc is None:
            from sim.fem.assembly import Discretization

            disc = Discretization(self.mesh)
            object.__setattr__(self, "_discretization", disc)
        return disc

    @property
    def groups(self) -> tuple[str, ...]:
        return GROUPS

    def tip_position(self, x: np.ndarray) -> np.ndarray:
        """(3,) tip position for nodal positions ``x`` (N, 3), m."""
        return self.tip.positions(self.mesh.hexes, x)[0]

    def excitation_vector(self, excitations: Mapping[str, float]) -> np.ndarray:
        """(B,) bundle excitations from a name -> value mapping (module docstring)."""
        return excitation_vector(self.bundle_names, excitations)

    def stiffness_scale(self, excitation: np.ndarray) -> np.ndarray:
        """(E,) per-element stiffness multiplier 1 + 9 a (ones without stiffening)."""
        if not self.activation_stiffening:
            return np.ones(self.mesh.element_count)
        a = np.clip(self.members.astype(float) @ np.asarray(excitation, float), 0.0, 1.0)
        return 1.0 + STIFFENING_FACTOR * a

    def with_sigma_max(self, sigma_max: np.ndarray) -> TongueModel:
        """The same model with element maximum stress ``sigma_max`` (B,) Pa per bundle (the
        FE data is shared)."""
        sig = np.asarray(sigma_max, dtype=float)
        if sig.shape != (len(self.bundle_names),) or not np.all(np.isfinite(sig) & (sig >= 0)):
            raise ValueError(
                f"sigma_max must be {len(self.bundle_names)} finite values >= 0 Pa, got {sig}"
            )
        out = replace(self, sigma_max=sig)
        if "_discretization" in self.__dict__:
            object.__setattr__(out, "_discretization", self.__dict__["_discretization"])
        return out

    def with_stiffening(self, on: bool) -> TongueModel:
        out = replace(self, activation_stiffening=bool(on))
        if "_discretization" in self.__dict__:
            object.__setattr__(out, "_discretization", self.__dict__["_discretization"])
        return out


def muscle_names(bundle_names: tuple[str, ...]) -> tuple[str, ...]:
    """Every accepted excitation name: the groups, then the bundles."""
    groups = tuple(g for g in GROUPS if any(bundle_group(n) == g for n in bundle_names))
    return groups + tuple(bundle_names)


def bundle_group(bundle: str) -> str:
    """The group of a bundle name: ``"GGP_L"`` -> ``"GGP"``; an unpaired bundle (``"SL"``) is
    its own group."""
    return bundle[:-2] if bundle.endswith(("_L", "_R")) else bundle


def excitation_vector(
    bundle_names: tuple[str, ...], excitations: Mapping[str, float]
) -> np.ndarray:
    """(B,) bundle excitations; raises :class:`ExcitationError` naming the bad entry."""
    out = np.zeros(len(bundle_names))
    known = muscle_names(bundle_names)
    for name, value in dict(excitations).items():
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ExcitationError(
                f"excitation of {name!r} must be a number in [0, 1], got {value!r}"
            ) from None
        if not np.isfinite(v) or v < 0.0 or v > 1.0:
            raise ExcitationError(f"excitation of {name!r} must lie in [0, 1], got {v!r}")
        hit = [i for i, b in enumerate(bundle_names) if b == name or bundle_group(b) == name]
        if not hit:
            groups = ", ".join(g for g in GROUPS if g in known)
            raise ExcitationError(
                f"unknown muscle {name!r}; use a group ({groups}) or a bundle "
                f"({', '.join(bundle_names)})"
            )
        out[hit] += v
    return np.minimum(out, 1.0)


@lru_cache(maxsize=2)
def builtin_field(spacing: float = DEFAULT_SPACING) -> MuscleField:
    """The pre-op muscle field of the built-in tongue (cached value)."""
    s = preop_surface()
    return reference_muscle_field(load_reference(), s.vertices, s.faces, spacing=spacing)


@lru_cache(maxsize=1)
def equal_work_sigma_max() -> np.ndarray:
    """(B,) Pa: the equal-work element maximum stress of each bundle of the built-in tongue
    (:mod:`sim.muscles.calibration`, step 1: the starting point of the response calibration)."""
    field = builtin_field()
    vol = field_bundle_volumes(field, DEFAULT_SPACING)
    sig = calibrated_sigma_max(reference_string_muscles(load_reference()), vol)
    sig.setflags(write=False)
    return sig


@lru_cache(maxsize=1)
def builtin_sigma_max() -> np.ndarray:
    """(B,) Pa: calibrated element maximum stress of each bundle of the built-in tongue: the
    stored response calibration (:data:`sim.muscles.calibration.CALIBRATION_PATH`), or the
    equal-work stress when no calibration is stored. A stored file that is malformed or does
    not fit the bundles raises :class:`sim.muscles.calibration.CalibrationError`."""
    if not CALIBRATION_PATH.exists():
        return equal_work_sigma_max()
    sig = load_calibration(CALIBRATION_PATH).for_bundles(builtin_field().bundle_names).copy()
    sig.setflags(write=False)
    return sig


@lru_cache(maxsize=1)
def reference_model() -> TongueModel:
    """The Buchaillard model with string muscles (cached value)."""
    ref = load_reference()
    mesh = reference_hexmesh(ref)
    strings = reference_string_muscles(ref)
    node_of_point = np.arange(len(ref.nodes))
    node_of_point[list(ref.styloid_nodes.values())] = -1
    bound = bind_strings(strings, node_of_point=node_of_point, node_count=mesh.node_count)
    names = tuple(m.name for m in ref.muscles)
    members = np.zeros((mesh.element_count, len(names)), dtype=bool)
    for b, m in enumerate(ref.muscles):
        members[m.elements, b] = True
    tip_node = ref.named_nodes["tip"]
    tip_elem = int(np.flatnonzero((ref.hexes == tip_node).any(axis=1))[0])
    weights = (ref.hexes[tip_elem] == tip_node).astype(float)[None, :]
    tip = EmbeddedPoints(element=np.array([tip_elem]), weights=weights)
    empty = ElementMuscles(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64), names)
    return TongueModel(
        kind="reference",
        mesh=mesh,
        tip=tip,
        bundle_names=names,
        fibres=empty,
        sigma_max=np.zeros(len(names)),
        strings=bound,
        members=members,
    )


def voxel_model_from(
    vm: VoxelMesh, field: MuscleField, sigma_max: np.ndarray, strings=None
) -> TongueModel:
    """A voxel model from any voxel mesh and muscle field (e.g. after surgery).

    ``sigma_max`` (B,) Pa: per-bundle element stress (use the pre-op calibration);
    ``strings``: the string muscles in space (default: the reference styloglossus fibres).
    """
    if strings is None:
        strings = reference_string_muscles(load_reference(), STRING_BUNDLES_VOXEL)
    all_entries = element_muscles(vm, field)
    fibres = all_entries.without_bundles(STRING_BUNDLES_VOXEL)
    free = ~strings.fixed
    used = np.zeros(len(strings.points), dtype=bool)
    used[strings.segments.ravel()] = True
    # embed only the points that the segments use (unused reference nodes stay unbound)
    pts = strings.points[free & used]
    embedding = _embed_inside(vm, pts)
    sub = _compact_points(strings, free & used)
    bound = bind_strings(
        sub, embedding=embedding, hexes=vm.mesh.hexes, node_count=vm.mesh.node_count
    )
    return TongueModel(
        kind="voxel",
        mesh=vm.mesh,
        tip=vm.tip,
        bundle_names=field.bundle_names,
        fibres=fibres,
        sigma_max=np.asarray(sigma_max, dtype=float),
        strings=bound,
        members=all_entries.membership(vm.mesh.element_count),
        voxel=vm,
    )


def _embed_inside(vm: VoxelMesh, points: np.ndarray) -> EmbeddedPoints:
    """Embed points in the voxel mesh; a point outside every element is attached to the
    nearest point of its nearest element (local coordinates clamped to the cell), so a
    string muscle pulls on the tissue surface instead of on an extrapolated point whose
    negative weights push some nodes outwards."""
    from sim.hexmesh import trilinear_weights

    emb = vm.embed(points)
    local = (points - vm.origin) / vm.spacing - vm.cells[emb.element]
    return EmbeddedPoints(emb.element, trilinear_weights(np.clip(local, 0.0, 1.0)))


def _compact_points(strings, keep_free: np.ndarray):
    """The strings with only the used free points and the fixed points, re-indexed."""
    from sim.muscles.strings import StringMuscles

    keep = keep_free | strings.fixed
    order = np.concatenate([np.flatnonzero(keep_free), np.flatnonzero(strings.fixed)])
    new_index = np.full(len(strings.points), -1, dtype=np.int64)
    new_index[order] = np.arange(len(order))
    seg = new_index[strings.segments]
    if (seg < 0).any() or not keep.any():
        raise ValueError("string segments use points that were dropped")
    return StringMuscles(
        strings.points[order],
        strings.fixed[order],
        seg,
        strings.bundle,
        strings.fascicle,
        strings.max_force,
        strings.bundle_names,
    )


@lru_cache(maxsize=4)
def voxel_model(element_volume: float) -> TongueModel:
    """The pre-op voxel model of the built-in tongue; ``element_volume`` in m^3 (cached)."""
    return voxel_model_from(preop_voxel_mesh(element_volume), builtin_field(), builtin_sigma_max())


def tongue_model(kind: str, element_volume: float | None = None) -> TongueModel:
    """``"reference"`` or ``"voxel"`` (``element_volume`` m^3 needed for voxel)."""
    if kind == "reference":
        return reference_model()
    if kind == "voxel":
        if element_volume is None or not element_volume > 0:
            raise ValueError(f"a voxel model needs a positive element volume, got {element_volume}")
        return voxel_model(float(element_volume))
    raise ValueError(f"unknown model {kind!r}; use 'reference' or 'voxel'")


class MuscleSolveError(RuntimeError):
    """No equilibrium was found for these excitations (the model is unstable there)."""

    code = "no_equilibrium"


@dataclass(frozen=True)
class MuscleResult:
    """A forward static simulation. ``excitation`` (B,) bundle excitations; ``x`` (N, 3) m;
    ``tip`` (3,) m; ``static``: the solver's :class:`sim.fem.static.StaticResult` (iterations,
    residual history, solves with the factorised tangent)."""

    kind: str
    excitation: np.ndarray
    gravity: bool
    x: np.ndarray
    tip: np.ndarray
    static: object

    @property
    def converged(self) -> bool:
        return bool(self.static.converged)

    @property
    def iterations(self) -> int:
        return int(self.static.iterations)

    @property
    def residual_norms(self) -> tuple[float, ...]:
        return tuple(self.static.residual_norms)


def fe_model(model: TongueModel, excitation: np.ndarray, gravity: bool = True, material=None):
    """The :class:`sim.fem.model.FEModel` of ``model`` at bundle excitations (B,): fibre
    entries with their bundle's excitation and stress, activation stiffening, gravity.
    ``material``: a :class:`sim.fem.material.MooneyRivlin` (default: the paper's)."""
    from sim.fem.material import MooneyRivlin
    from sim.fem.model import FEModel, FibreEntries

    u = np.asarray(excitation, dtype=float)
    f = model.fibres
    fibres = None
    if len(f):
        fibres = FibreEntries(f.element, f.direction, u[f.bundle], model.sigma_max[f.bundle])
    return FEModel.from_mesh(
        model.mesh,
        material=material or MooneyRivlin(),
        stiffness_scale=model.stiffness_scale(u),
        fibres=fibres,
        blemker=model.fibre_law,
        gravity=(0.0, 0.0, -9.81) if gravity else (0.0, 0.0, 0.0),
        discretization=model.discretization,
    )


def string_terms(model: TongueModel, excitation: np.ndarray) -> tuple:
    """The extra force terms (:class:`sim.fem.loads.ForceTerm`) of the string muscles at
    bundle excitations (B,): one term, or none when no string bundle is excited."""
    u = np.asarray(excitation, dtype=float)
    return (model.strings.with_excitation(u),) if u[model.strings.strings.bundle].any() else ()


def simulate_static(
    model: TongueModel,
    excitations: Mapping[str, float],
    gravity: bool = True,
    start: np.ndarray | None = None,
    device: str | None = None,
    options=None,
    keep_factor: bool = False,
) -> MuscleResult:
    """Static equilibrium of ``model`` under the named excitations (module docstring), with
    gravity unless ``gravity=False``. ``start`` (N, 3): initial positions (e.g. the passive
    solution; default: rest). ``options``: :class:`sim.fem.static.NewtonOptions`
    (default: the defaults, with ``shift_first`` when a bundle is excited).
    ``keep_factor``: see :func:`sim.fem.static.solve_static` (for sensitivities). Raises
    :class:`ExcitationError` for bad excitations and :class:`MuscleSolveError` when no
    equilibrium is found."""
    from sim.fem.loads import Loads
    from sim.fem.static import NewtonOptions, StaticSolveError, solve_static

    u = model.excitation_vector(excitations)
    fe = fe_model(model, u, gravity)
    terms = string_terms(model, u)
    if options is None and u.any():  # the first tangent is indefinite (NewtonShift.start)
        options = NewtonOptions(shift_first=True)
    try:
        res = solve_static(
            fe,
            Loads(forces=terms),
            x0=start,
            options=options,
            device=device,
            keep_factor=keep_factor,
        )
    except StaticSolveError as exc:
        active = {n: float(v) for n, v in zip(model.bundle_names, u, strict=True) if v > 0}
        raise MuscleSolveError(
            f"{model.kind} model: no equilibrium for excitations {active or 'none'}: {exc}"
        ) from exc
    return MuscleResult(
        kind=model.kind,
        excitation=u,
        gravity=bool(gravity),
        x=res.x,
        tip=model.tip_position(res.x),
        static=res,
    )
