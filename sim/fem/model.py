"""The FE model: an immutable value holding the mesh, the material, fibres and body loads.

Model / state / control: an :class:`FEModel` is the static description (mesh, fixed nodes,
material, per-element stiffness scale, fibre entries with their excitations, density,
gravity, damping); a state is nodal positions x (N, 3) m (and velocities v (N, 3) m/s); the
control is the fibre excitation vector u (M,) in [0, 1] (``model.with_excitation(u)``, or
:class:`sim.fem.loads.Loads` for time-dependent control). Surgery builds a new model.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from sim.fem.assembly import Discretization
from sim.fem.material import BlemkerParams, MooneyRivlin
from sim.hexmesh import HexMesh


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class FibreEntries:
    """Element muscle fibres: M entries, an element may hold several (one per bundle).

    ``element``: (M,) int, the element of each entry; ``direction``: (M, 3) unit rest
    direction a0; ``excitation``: (M,) in [0, 1]; ``sigma_max``: (M,) Pa (Blemker σmax).
    """

    element: np.ndarray
    direction: np.ndarray
    excitation: np.ndarray
    sigma_max: np.ndarray

    def __post_init__(self) -> None:
        el = np.asarray(self.element, dtype=np.int64).reshape(-1)
        m = len(el)
        d = np.asarray(self.direction, dtype=float)
        u = np.asarray(self.excitation, dtype=float).reshape(-1)
        s = np.asarray(self.sigma_max, dtype=float).reshape(-1)
        if d.shape != (m, 3):
            raise ValueError(f"fibre direction must be ({m}, 3), got {d.shape}")
        if u.shape != (m,) or s.shape != (m,):
            raise ValueError(
                f"fibre excitation and sigma_max must be ({m},), got {u.shape} and {s.shape}"
            )
        norms = np.linalg.norm(d, axis=1)
        if m and not np.allclose(norms, 1.0, atol=1e-6):
            bad = int(np.argmax(np.abs(norms - 1.0)))
            raise ValueError(
                f"fibre directions must be unit vectors (entry {bad}: |a0|={norms[bad]})"
            )
        if m and (not np.all(np.isfinite(u)) or u.min() < 0.0 or u.max() > 1.0):
            raise ValueError("fibre excitations must lie in [0, 1]")
        if m and (not np.all(np.isfinite(s)) or s.min() < 0.0):
            raise ValueError("fibre sigma_max must be non-negative and finite")
        object.__setattr__(self, "element", _frozen(el))
        object.__setattr__(self, "direction", _frozen(d))
        object.__setattr__(self, "excitation", _frozen(u))
        object.__setattr__(self, "sigma_max", _frozen(s))

    def __len__(self) -> int:
        return len(self.element)

    def with_excitation(self, excitation: np.ndarray) -> FibreEntries:
        """The same fibres with excitation (M,) replaced."""
        return replace(self, excitation=np.asarray(excitation, dtype=float))

    @staticmethod
    def empty() -> FibreEntries:
        return FibreEntries(np.zeros(0, int), np.zeros((0, 3)), np.zeros(0), np.zeros(0))


@dataclass(frozen=True)
class FEModel:
    """A hyperelastic, nearly incompressible hex FE model (SI units).

    ``stiffness_scale`` (E,) multiplies C10..C02 and κ per element (fibrosis, activation
    stiffening); ``None`` means 1 everywhere. ``fibres``: :class:`FibreEntries` or None.
    ``gravity``: (3,) m/s². Rayleigh damping C = ``rayleigh_alpha`` M + ``rayleigh_beta`` K
    with the lumped (row-sum) mass matrix M. Build with :meth:`from_mesh`; derive variants
    with the ``with_*`` methods, which share the mesh's precomputed :class:`Discretization`.
    """

    mesh: HexMesh
    material: MooneyRivlin = MooneyRivlin()
    stiffness_scale: np.ndarray | None = None
    fibres: FibreEntries | None = None
    blemker: BlemkerParams = BlemkerParams()
    density: float = 1040.0
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    rayleigh_alpha: float = 40.0
    rayleigh_beta: float = 0.03
    discretization: Discretization | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        E = self.mesh.element_count
        if self.stiffness_scale is not None:
            s = np.asarray(self.stiffness_scale, dtype=float).reshape(-1)
            if s.shape != (E,):
                raise ValueError(
                    f"stiffness_scale must have one value per element ({E}), got {s.shape}"
                )
            if not np.all(np.isfinite(s)) or s.min() <= 0:
                raise ValueError("stiffness_scale must be positive and finite")
            object.__setattr__(self, "stiffness_scale", _frozen(s))
        if self.fibres is not None and len(self.fibres):
            el = self.fibres.element
            if el.min() < 0 or el.max() >= E:
                raise ValueError(f"fibre element index out of range [0, {E})")
        if not self.density > 0:
            raise ValueError(f"density must be positive, got {self.density} kg/m^3")
        g = tuple(float(c) for c in self.gravity)
        if len(g) != 3 or not np.all(np.isfinite(g)):
            raise ValueError(f"gravity must be 3 finite numbers, got {self.gravity}")
        object.__setattr__(self, "gravity", g)
        if self.rayleigh_alpha < 0 or self.rayleigh_beta < 0:
            raise ValueError("Rayleigh damping coefficients must be non-negative")
        if self.discretization is None or self.discretization.mesh is not self.mesh:
            object.__setattr__(self, "discretization", Discretization(self.mesh))

    @staticmethod
    def from_mesh(mesh: HexMesh, **kwargs) -> FEModel:
        """A model of ``mesh`` (keyword arguments: any field of :class:`FEModel`)."""
        return FEModel(mesh=mesh, **kwargs)

    @property
    def scale(self) -> np.ndarray:
        """(E,) per-element stiffness scale (ones when unset)."""
        if self.stiffness_scale is None:
            return np.ones(self.mesh.element_count)
        return self.stiffness_scale

    @property
    def fibre_entries(self) -> FibreEntries:
        return self.fibres if self.fibres is not None else FibreEntries.empty()

    @property
    def node_mass(self) -> np.ndarray:
        """(N,) lumped nodal mass, kg."""
        return self.density * self.discretization.node_volume

    def gravity_forces(self) -> np.ndarray:
        """(N, 3) nodal gravity forces ρ g ∫ N_a dV, N (equal to lumped mass x g)."""
        return self.node_mass[:, None] * np.asarray(self.gravity)[None, :]

    def with_material(self, material: MooneyRivlin) -> FEModel:
        return replace(self, material=material)

    def with_bulk_modulus(self, kappa: float) -> FEModel:
        return replace(self, material=replace(self.material, bulk_modulus=float(kappa)))

    def with_stiffness_scale(self, scale: np.ndarray | None) -> FEModel:
        return replace(self, stiffness_scale=scale)

    def with_fibres(self, fibres: FibreEntries | None) -> FEModel:
        return replace(self, fibres=fibres)

    def with_excitation(self, excitation: np.ndarray) -> FEModel:
        """The model with fibre excitations (M,) replaced (requires fibres)."""
        if self.fibres is None:
            raise ValueError("this model has no fibres to excite")
        return replace(self, fibres=self.fibres.with_excitation(excitation))

    def with_gravity(self, gravity) -> FEModel:
        return replace(self, gravity=tuple(gravity))
