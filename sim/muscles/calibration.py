"""Per-bundle maximum stress of the element (Blemker) muscles, calibrated on the reference model.

How: by equal work. When every fibre of a bundle shortens by the same small strain ``eps``, the
reference bundle's string muscles at full excitation do the work ``eps * sum_s F_s L_s`` (segment
force times rest length, summed over the bundle's segments: :meth:`StringMuscles.work_capacity`,
with ArtiSynth's force distribution). A Blemker element muscle at optimal length
(``fa(1) = 1``) under the isochoric contraction ``diag(eps, -eps/2, -eps/2)`` in fibre axes does
``eps * sigma_max`` per unit volume (the deviatoric stress ``sigma_max (a a^T - I/3)`` contracted
with that strain rate gives exactly ``sigma_max``). Equal work over the bundle volume ``V_b``::

    sigma_max_b = sum_s F_s L_s / V_b

``V_b`` is the volume of the bundle in the pre-operative muscle field (its sample count times the
lattice cell volume), not of any one voxel mesh: so the calibration is one value per bundle for
every element size, and a resection that removes part of a bundle removes that part of its force
instead of being calibrated away. The styloglossus stays a string muscle and gets no element
stress.
"""

from __future__ import annotations

import numpy as np

from sim.muscle_field import MuscleField
from sim.muscles.strings import StringMuscles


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
