"""Per-bundle maximum stress of the element (Blemker) muscles, calibrated on the reference model.

Two steps, one value per bundle for every element size (so a resection that removes part of a
bundle removes that part of its force instead of being calibrated away).

1. **Equal work** (the starting point, and the fallback when no response calibration is
   stored). When every fibre of a bundle shortens by the same small strain ``eps``, the
   reference bundle's string muscles at full excitation do the work ``eps * sum_s F_s L_s``
   (segment force times rest length, summed over the bundle's segments:
   :meth:`StringMuscles.work_capacity`, with ArtiSynth's force distribution). A Blemker element
   muscle at optimal length (``fa(1) = 1``) under the isochoric contraction
   ``diag(eps, -eps/2, -eps/2)`` in fibre axes does ``eps * sigma_max`` per unit volume (the
   deviatoric stress ``sigma_max (a a^T - I/3)`` contracted with that strain rate gives exactly
   ``sigma_max``). Equal work over the bundle volume ``V_b``::

       sigma_max_b = sum_s F_s L_s / V_b

   ``V_b`` is the volume of the bundle in the pre-operative muscle field (its sample count times
   the lattice cell volume), not of any one voxel mesh.

2. **Equal response** (used when :data:`CALIBRATION_PATH` exists; none is shipped). Equal
   work ignores how the voxel mesh and fibre field differ from the reference's (and, until
   the element muscles became active-only in December 2026, the Blemker passive fibre stress
   ``sigma_max * fp(r)``, up to ~30x the Mooney-Rivlin stiffness along stretched fibres, which
   the string muscles do not have). So each bilateral group gets one factor ``k_g`` on the
   equal-work stress of its bundles (the same on both sides), found by matching the reference
   model's response: with the group at the reference excitation (50 %, or just below
   instability), the voxel model's displacement of the tracked points from its passive
   equilibrium (the tongue tip; for TRANS and VERT two lateral points) has the same component
   along the reference displacement as the reference's. The root is found by secant steps on
   ``log k_g`` with forward static solves, group after group (Gauss-Seidel), at 16 mm^3;
   :func:`sim.studies.reference_comparison.calibrate_muscles` does it and ``glossplan study
   calibrate-muscles`` writes the file. The stored file (:data:`CALIBRATION_PATH`) keeps the
   per-bundle stresses, the factors, and the provenance (element size, method, and per group
   the displacements and the residual reached).

The styloglossus stays a string muscle in the voxel model and gets no element stress.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim.muscle_field import MuscleField
from sim.muscles.strings import StringMuscles

CALIBRATION_PATH = Path(__file__).with_name("calibration.json")
"""The stored response calibration of the built-in tongue (module docstring, step 2)."""

FORMAT = "glossplan muscle calibration 1"


class CalibrationError(ValueError):
    """A calibration file or value is malformed or does not fit the model's bundles."""


def field_bundle_volumes(field: MuscleField, spacing: float) -> np.ndarray:
    """(B,) float, m^3: volume of each bundle in a lattice field of spacing ``spacing`` m."""
    counts = np.bincount(field.bundle[field.bundle >= 0], minlength=len(field.bundle_names))
    return counts * float(spacing) ** 3


def calibrated_sigma_max(strings: StringMuscles, bundle_volumes: np.ndarray) -> np.ndarray:
    """(B,) float, Pa: the equal-work maximum stress of each bundle (module docstring).

    ``strings``: the reference string muscles (same ``bundle_names`` order as the volumes);
    ``bundle_volumes`` (B,) m^3. Bundles with no volume get 0.
    """
    vol = np.asarray(bundle_volumes, dtype=float)
    if vol.shape != (len(strings.bundle_names),):
        raise ValueError(
            f"bundle_volumes must have shape ({len(strings.bundle_names)},), got {vol.shape}"
        )
    work = strings.work_capacity()
    return np.divide(work, vol, out=np.zeros_like(work), where=vol > 0)


def scaled_sigma_max(
    equal_work: np.ndarray, bundle_names: tuple[str, ...], factors: dict[str, float]
) -> np.ndarray:
    """(B,) Pa: ``equal_work`` (B,) times the factor of each bundle's group (1 if absent)."""
    from sim.muscles.model import bundle_group

    k = np.array([float(factors.get(bundle_group(b), 1.0)) for b in bundle_names])
    if not np.all(np.isfinite(k) & (k > 0)):
        raise CalibrationError(f"calibration factors must be positive, got {factors}")
    return np.asarray(equal_work, dtype=float) * k


@dataclass(frozen=True)
class MuscleCalibration:
    """Element maximum stress per bundle with its provenance (module docstring).

    ``bundle_names`` (B,); ``sigma_max`` (B,) Pa, the stress the models use; ``equal_work``
    (B,) Pa, the equal-work starting point; ``factors``: group -> k_g (sigma_max = k_g x
    equal_work for the group's bundles). ``element_volume``: m^3 of the voxel model it was
    found on; ``method``: one line; ``groups``: group -> provenance (reference excitation,
    displacements in mm, relative error reached, status) as plain JSON values.
    """

    bundle_names: tuple[str, ...]
    sigma_max: np.ndarray
    equal_work: np.ndarray
    factors: dict[str, float]
    element_volume: float
    method: str
    groups: dict[str, dict] = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = tuple(self.bundle_names)
        object.__setattr__(self, "bundle_names", names)
        for attr in ("sigma_max", "equal_work"):
            a = np.asarray(getattr(self, attr), dtype=float)
            if a.shape != (len(names),):
                raise CalibrationError(f"{attr} must have {len(names)} values, got {a.shape}")
            if not np.all(np.isfinite(a) & (a >= 0)):
                raise CalibrationError(f"{attr} must be finite and >= 0 Pa")
            a = a.copy()
            a.setflags(write=False)
            object.__setattr__(self, attr, a)
        if not (np.isfinite(self.element_volume) and self.element_volume > 0):
            raise CalibrationError(f"element volume must be positive, got {self.element_volume}")
        from sim.muscles.model import bundle_group

        groups = {bundle_group(b) for b in names}
        unknown = set(self.factors) - groups
        if unknown:
            raise CalibrationError(f"factors for unknown groups {sorted(unknown)}")
        expected = scaled_sigma_max(self.equal_work, names, self.factors)
        if not np.allclose(self.sigma_max, expected, rtol=1e-6, atol=1e-9):
            raise CalibrationError("sigma_max is not the equal-work stress times the factors")

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "method": self.method,
            "element_volume_mm3": self.element_volume * 1e9,
            "factors": {g: float(k) for g, k in self.factors.items()},
            "bundles": {
                b: {"sigma_max_pa": float(s), "equal_work_sigma_max_pa": float(e)}
                for b, s, e in zip(self.bundle_names, self.sigma_max, self.equal_work, strict=True)
            },
            "groups": self.groups,
        }

    @classmethod
    def from_json(cls, data: dict) -> MuscleCalibration:
        """The calibration from :meth:`to_json`'s dict; raises :class:`CalibrationError`."""
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise CalibrationError(f"not a muscle calibration (expected format {FORMAT!r})")
        try:
            bundles = data["bundles"]
            names = tuple(bundles)
            return cls(
                bundle_names=names,
                sigma_max=np.array([bundles[b]["sigma_max_pa"] for b in names], dtype=float),
                equal_work=np.array(
                    [bundles[b]["equal_work_sigma_max_pa"] for b in names], dtype=float
                ),
                factors={str(g): float(k) for g, k in data["factors"].items()},
                element_volume=float(data["element_volume_mm3"]) * 1e-9,
                method=str(data["method"]),
                groups=dict(data.get("groups", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, CalibrationError):
                raise
            raise CalibrationError(f"malformed muscle calibration: {exc!r}") from None

    def for_bundles(self, bundle_names: tuple[str, ...]) -> np.ndarray:
        """(B,) Pa in the order of ``bundle_names``; raises :class:`CalibrationError` when the
        bundles differ from the calibrated ones."""
        if set(bundle_names) != set(self.bundle_names):
            raise CalibrationError(
                f"calibration is for bundles {self.bundle_names}, the model has {bundle_names}"
            )
        index = {b: i for i, b in enumerate(self.bundle_names)}
        return self.sigma_max[[index[b] for b in bundle_names]]


def write_calibration(calibration: MuscleCalibration, path: Path) -> Path:
    path = Path(path)
    path.write_text(json.dumps(calibration.to_json(), indent=1) + "\n", encoding="utf-8")
    return path


def load_calibration(path: Path = CALIBRATION_PATH) -> MuscleCalibration:
    """The stored calibration; raises :class:`CalibrationError` naming the file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"cannot read muscle calibration {path}: {exc}") from None
    except (UnicodeDecodeError, RecursionError):  # a binary file, or no calibration at all
        raise CalibrationError(
            f"cannot read muscle calibration {path}: it is not a JSON text file"
        ) from None
    try:
        return MuscleCalibration.from_json(data)
    except CalibrationError as exc:
        raise CalibrationError(f"{path}: {exc}") from None
