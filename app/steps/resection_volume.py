"""Plan step ``resection_volume``: the cone-like resection volume under the selected area
(:func:`sim.resection.resection_volume`): apex depth, halfway scale and depth, and optional
per-vertex drags of the halfway ring (a dragged apex is recorded as its apex depth, see
:func:`sim.resection.dragged_apex`)."""

from __future__ import annotations

import numpy as np

from app.steps.spec import MM, MM3, Artifact, module_step
from sim.resection import PARAMETER_RANGES, ResectionParams

_DEFAULTS = ResectionParams()


def _length_mm(name: str, description: str) -> dict:
    lo, hi = PARAMETER_RANGES[name]
    return {
        "type": "number",
        "minimum": lo / MM,
        "maximum": hi / MM,
        "default": getattr(_DEFAULTS, name) / MM,
        "description": description,
    }


INPUT_SCHEMA = {
    "type": "object",
    "properties": {
        "apex_depth_mm": _length_mm(
            "apex_depth",
            "depth of the apex Pc along the area's normal, mm, below the area's deepest point "
            "(its centre, or lower where the area curves away from its normal)",
        ),
        "halfway_scale": {
            "type": "number",
            "minimum": PARAMETER_RANGES["halfway_scale"][0],
            "maximum": PARAMETER_RANGES["halfway_scale"][1],
            "default": _DEFAULTS.halfway_scale,
            "description": "scale of the halfway ring Phw parallel to the area (0.5 halves the "
            "edges Pv-Pc; near 1 gives a round bowl, small a pointed wedge)",
        },
        "halfway_depth_mm": _length_mm(
            "halfway_depth",
            "depth of the halfway ring's plane below the area's deepest point, as the apex "
            "depth, mm (at least 0.5 mm less than the apex depth)",
        ),
        "lift_mm": _length_mm(
            "lift", "lift of the volume's top above the surface so that its walls cut cleanly, mm"
        ),
        "halfway_offsets_mm": {
            "type": ["array", "null"],
            "default": None,
            "maxItems": 2000,
            "description": "optional drag of each halfway vertex Phw(i), mm: one [dx, dy, dz] "
            "per border vertex of the selection (each at most 20 mm long), or null",
            "items": {
                "type": "array",
                "minItems": 3,
                "maxItems": 3,
                "items": {"type": "number", "minimum": -100.0, "maximum": 100.0},
            },
        },
    },
    "additionalProperties": False,
}


def params_of(inputs: dict) -> ResectionParams:
    """The :class:`sim.resection.ResectionParams` (SI) of recorded inputs (mm)."""
    offsets = inputs["halfway_offsets_mm"]
    return ResectionParams(
        apex_depth=inputs["apex_depth_mm"] * MM,
        halfway_scale=float(inputs["halfway_scale"]),
        halfway_depth=inputs["halfway_depth_mm"] * MM,
        lift=inputs["lift_mm"] * MM,
        halfway_offsets=None if offsets is None else np.asarray(offsets, dtype=float) * MM,
    )


def compute(inputs: dict, previous: dict, progress):
    from sim.resection import resection_volume

    progress(0.0, "building the volume")
    return resection_volume(previous["preop"].surface, previous["delineation"], params_of(inputs))


def summarize(volume) -> dict:
    c = volume.closure
    return {
        "volume_mm3": float(volume.volume / MM3),
        "border_vertex_count": int(len(volume.border)),
        "apex_mm": (np.asarray(volume.apex) / MM).tolist(),
        "centre_mm": (np.asarray(volume.centre) / MM).tolist(),
        "normal": np.asarray(volume.normal).tolist(),
        "closure_start_mm": (np.asarray(c.start) / MM).tolist(),
        "closure_end_mm": (np.asarray(c.end) / MM).tolist(),
        "closure_length_mm": float(c.length / MM),
        "closure_width_mm": float(c.width / MM),
    }


STEP = module_step(
    __name__,
    "Resection volume",
    heavy=False,
    artifacts=(
        Artifact("volume", "surface", "the closed resection volume", lambda v, p: v.mesh()),
    ),
)
