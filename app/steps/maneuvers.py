"""Plan step ``maneuvers``: predicted mobility (paper, "Patient case", Figure 10). Inverse
simulation on the pre-op model finds each maneuver's excitations (tongue-tip targets given as
displacements from the rest tip); the same excitations drive the pre-op model, the post-op
model without fibrosis and the post-op model with each fibrosis variant
(:func:`sim.maneuvers.run_maneuvers`). Runs as a job (heavy); the full report comes from
:func:`app.evaluate.session_report`."""

from __future__ import annotations

from app.steps.spec import MM, module_step

PAPER_MANEUVERS = (
    {"name": "forward", "tip_displacement_mm": [-8.0, 0.0, 0.0]},
    {"name": "up", "tip_displacement_mm": [0.0, 0.0, 8.0]},
    {"name": "down", "tip_displacement_mm": [0.0, 0.0, -8.0]},
    {"name": "left", "tip_displacement_mm": [0.0, -8.0, 0.0]},
    {"name": "right", "tip_displacement_mm": [0.0, 8.0, 0.0]},
    {"name": "retraction", "tip_displacement_mm": [8.0, 0.0, 0.0]},
)
"""The paper's six movements, 8 mm each way from the rest tip (+x posterior, y > 0 right)."""

PAPER_VARIANTS = tuple(
    {"extent_mm": e, "factor": f} for e in (7.0, 14.0) for f in (6.0, 12.0, 24.0)
)
"""Fibrosis of 7 and 14 mm, stiffness x 6, 12 and 24 (paper, Figure 10)."""

_VECTOR_MM = {
    "type": "array",
    "minItems": 3,
    "maxItems": 3,
    "items": {"type": "number", "minimum": -50.0, "maximum": 50.0},
}

INPUT_SCHEMA = {
    "type": "object",
    "properties": {
        "maneuvers": {
            "type": "array",
            "minItems": 1,
            "maxItems": 12,
            "default": [dict(m) for m in PAPER_MANEUVERS],
            "description": "named tongue-tip targets: displacement of the tip from its rest "
            "position (pre-op model under gravity), mm, model frame (+x posterior, +z up, "
            "y > 0 the patient's right); 'left' and 'right' give the asymmetry",
            "items": {
                "type": "object",
                "required": ["name", "tip_displacement_mm"],
                "properties": {
                    "name": {"type": "string", "pattern": "^[a-z][a-z0-9_]{0,31}$"},
                    "tip_displacement_mm": _VECTOR_MM,
                },
                "additionalProperties": False,
            },
        },
        "fibrosis_variants": {
            "type": "array",
            "maxItems": 12,
            "default": [dict(v) for v in PAPER_VARIANTS],
            "description": "post-op variants with fibrosis (the variant without fibrosis, "
            "'postop', is always run): extent around the sutured wound, mm, and stiffness "
            "factor",
            "items": {
                "type": "object",
                "required": ["extent_mm", "factor"],
                "properties": {
                    "extent_mm": {"type": "number", "exclusiveMinimum": 0.0, "maximum": 50.0},
                    "factor": {"type": "number", "exclusiveMinimum": 1.0, "maximum": 100.0},
                },
                "additionalProperties": False,
            },
        },
        "inverse_tolerance_mm": {
            "type": "number",
            "minimum": 0.01,
            "maximum": 5.0,
            "default": 0.1,
            "description": "a target counts as reached when the tip is this close, mm",
        },
    },
    "additionalProperties": False,
}


def check(inputs: dict) -> None:
    """The maneuvers and fibrosis variants as the simulation will take them: at least one
    maneuver, no two of one name, no zero target, no two variants of one name."""
    from app.evaluate import maneuvers_of
    from sim.maneuvers import check_maneuvers, check_variants

    maneuvers, variants = maneuvers_of(inputs)
    check_maneuvers(maneuvers)
    check_variants(variants)


def compute(inputs: dict, previous: dict, progress):
    from app.evaluate import compute_maneuvers

    return compute_maneuvers(inputs, previous, progress)


def warnings_of(result) -> list[str]:
    """One line per maneuver whose target the pre-op model does not reach: its travelled
    distances are those of the closest excitations found."""
    return [
        f"maneuver '{p.maneuver}': the pre-op tongue does not reach its target ({p.status}, "
        f"{p.residual / MM:.1f} mm short); its distances are for the nearest it gets"
        for p in result.patterns
        if p.status != "reached"
    ]


def summarize(result) -> dict:
    return {
        "warnings": warnings_of(result),
        "travelled_distance_mm": result.distances_mm(),
        "straight_line_mm": result.straight_lines_mm(),
        "asymmetry": result.to_json()["asymmetry"],
        "inverse": {
            p.maneuver: {"residual_mm": float(p.residual / MM), "status": p.status}
            for p in result.patterns
        },
    }


def summary_as_now(summary: dict) -> dict:
    """A summary saved before the travelled distance was measured along the maneuver's
    direction (20 December 2026), in today's keys: its ``travelled_distance_mm`` was the
    straight-line distance, so it becomes ``straight_line_mm``. From 17 December it also
    held the travel along the direction as ``reach_along_direction_mm``, which becomes the
    travelled distance (and the left-right asymmetry is taken from it); before that there
    is none, so the summary has no travelled distance (and no asymmetry) until the step is
    recomputed. A current summary is returned as it is."""
    from sim.maneuvers import asymmetry

    if "straight_line_mm" in summary or "travelled_distance_mm" not in summary:
        return summary
    out = {k: v for k, v in summary.items() if k not in ("reach_along_direction_mm", "asymmetry")}
    del out["travelled_distance_mm"]
    along = summary.get("reach_along_direction_mm")
    if along is not None:
        out["travelled_distance_mm"] = along
    out["straight_line_mm"] = summary["travelled_distance_mm"]
    if along is not None and "asymmetry" in summary:
        out["asymmetry"] = asymmetry(along)
    return out


STEP = module_step(__name__, "Maneuvers", heavy=True)
