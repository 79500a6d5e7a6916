"""Is fibrosis's effect on the patient case passive? Tip travel with a contractile scar (the
post-op model's scar elements keep their muscle, as the paper's model and ours do) against a
non-contractile one (no muscle entries and no activation stiffening in scar elements); JSON.

Runs the patient case (``cases/patient_t1_right.json``) through the post-op model and the
inverse simulation of the chosen maneuvers on the pre-op model, then drives the post-op
model without fibrosis and with ``--extent`` mm x ``--factor`` fibrosis, both ways. Prints
the travelled distance (along the maneuver's direction) per maneuver and model, and the tip's
straight-line displacement per pattern and model, mm. ``--muscle HG_R=0.1`` (repeatable) adds
a one-muscle pattern beside the maneuvers (it has no direction of its own: only its
displacement is printed); ``--gravity off`` runs rest and maneuvers without
gravity (every variant then rests in the same shape, the post-op mesh's), ``both`` both ways.

    python benchmarks/scar_contractility.py [--element-volume 16] [--extent 14] [--factor 24]
        [--maneuvers forward,down,left,right] [--muscle HG_R=0.1 ...] [--gravity on|off|both]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

CASE = Path(__file__).resolve().parents[1] / "cases" / "patient_t1_right.json"


def non_contractile(tongue, scar: np.ndarray):
    """``tongue`` with no muscle in the elements flagged by ``scar`` (E,): their muscle
    entries and their bundle membership (activation stiffening) removed."""
    from sim.muscles.elements import ElementMuscles

    f = tongue.fibres
    keep = ~scar[f.element]
    fibres = ElementMuscles(f.element[keep], f.direction[keep], f.bundle[keep], f.bundle_names)
    members = tongue.members.copy()
    members[scar] = False
    return replace(tongue, fibres=fibres, members=members)


def main() -> None:
    from app.evaluate import evaluate_case, load_case
    from sim.maneuvers import FibrosisVariant, rest_tip, tip_travel, with_fibrosis

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--element-volume", type=float, default=16.0, help="mm^3 (default 16)")
    p.add_argument("--extent", type=float, default=14.0, help="fibrosis extent, mm")
    p.add_argument("--factor", type=float, default=24.0, help="fibrosis stiffness factor")
    p.add_argument("--maneuvers", default="forward,down,left,right")
    p.add_argument("--muscle", action="append", default=[], help="NAME=EXCITATION pattern")
    p.add_argument("--gravity", choices=("on", "off", "both"), default="on")
    args = p.parse_args()
    start = time.perf_counter()
    wanted = args.maneuvers.split(",")
    case = load_case(CASE)
    for step in case["steps"]:
        if step["step"] == "maneuvers":
            step["inputs"]["maneuvers"] = [
                m for m in step["inputs"]["maneuvers"] if m["name"] in wanted
            ]
            step["inputs"]["fibrosis_variants"] = []
    evaluation = evaluate_case(case, args.element_volume)
    patterns = list(evaluation.values["maneuvers"].patterns)
    directed = {p.maneuver for p in patterns}
    for item in args.muscle:
        name, value = item.split("=")
        patterns.append(replace(patterns[0], maneuver=item, excitations={name: float(value)}))
    postop = evaluation.values["postop"]
    variant = FibrosisVariant(args.extent * 1e-3, args.factor)
    scarred = with_fibrosis(postop, variant)
    scale = scarred.fibrosis_scale()
    models = {
        "postop": (postop.tongue, None),
        f"{variant.name}": (scarred.tongue, scale),
        f"{variant.name}_non_contractile": (
            non_contractile(scarred.tongue, scarred.fibrosis),
            scale,
        ),
    }
    runs = {"on": (True,), "off": (False,), "both": (True, False)}[args.gravity]
    travel = {g: {p.maneuver: {} for p in patterns if p.maneuver in directed} for g in runs}
    displacement = {g: {p.maneuver: {} for p in patterns} for g in runs}
    rest_tips = {g: {} for g in runs}
    for gravity in runs:
        for name, (tongue, s) in models.items():
            rest = rest_tip(tongue, s, gravity)
            rest_tips[gravity][name] = (rest[0] / 1e-3).round(3).tolist()
            for pattern in patterns:
                t, _ = tip_travel(tongue, pattern, name, s, rest, gravity=gravity)
                displacement[gravity][pattern.maneuver][name] = float(t.straight_line / 1e-3)
                if pattern.maneuver in directed:
                    travel[gravity][pattern.maneuver][name] = float(t.distance / 1e-3)
    label = {True: "with_gravity", False: "without_gravity"}
    print(
        json.dumps(
            {
                "study": "scar_contractility",
                "element_volume_mm3": args.element_volume,
                "scar_elements": int(scarred.fibrosis.sum()),
                "scar_muscle_entries": int(scarred.fibrosis[postop.tongue.fibres.element].sum()),
                "travelled_distance_mm": {label[g]: v for g, v in travel.items()},
                "straight_line_mm": {label[g]: v for g, v in displacement.items()},
                "rest_tip_mm": {label[g]: v for g, v in rest_tips.items()},
                "seconds": time.perf_counter() - start,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
