"""The paper's evaluation of a patient case as one function (``glossplan evaluate`` and the
session's ``maneuvers`` step share it, so both give the same report).

- :func:`compute_maneuvers`: the ``maneuvers`` step's computation (inverse simulation on the
  pre-op model, forward simulations on every post-op variant).
- :func:`evaluate_case`: every step of a case file, in order, with the step registry's own
  computations, timed per stage; progress through a callback ``progress(fraction, message)``.
- :func:`results_of`: the ``results.json`` dictionary (millimetres and cm^3, labelled) of the
  step values; :func:`write_outputs`: report.html, results.json, results.csv and the meshes
  (STL, mm) into a folder; :func:`session_report`: results and HTML of a session's plan.
"""

from __future__ import annotations

import copy
import json
import os
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MM = 1e-3
MM3 = 1e-9
CM3 = 1e-6

STAGE_WEIGHTS = {
    "preop": 1.0,
    "delineation": 0.2,
    "resection_volume": 0.2,
    "resection": 2.0,
    "suture": 4.0,
    "postop": 1.0,
    "maneuvers": 30.0,
}
"""Rough share of each step in the whole run (for the progress fraction)."""

Progress = Callable[..., None]


def _quiet(fraction: float, message: str = "", frame: Any = None) -> None:
    return None


def variant_of(variant: Mapping):
    """The :class:`sim.maneuvers.FibrosisVariant` of one fibrosis variant of the
    ``maneuvers`` step's inputs (``extent_mm``, ``factor``)."""
    from sim.maneuvers import FibrosisVariant

    return FibrosisVariant(float(variant["extent_mm"]) * MM, float(variant["factor"]))


def maneuvers_of(inputs: Mapping) -> tuple[list, list]:
    """The :class:`sim.maneuvers.Maneuver` list and the :class:`FibrosisVariant` list
    (``postop`` without fibrosis first) of the ``maneuvers`` step's inputs (mm)."""
    from sim.maneuvers import FibrosisVariant, Maneuver

    maneuvers = [
        Maneuver(m["name"], tuple(np.asarray(m["tip_displacement_mm"], float) * MM))
        for m in inputs["maneuvers"]
    ]
    variants = [FibrosisVariant(0.0, 1.0)] + [variant_of(v) for v in inputs["fibrosis_variants"]]
    return maneuvers, variants


def compute_maneuvers(inputs: Mapping, previous: Mapping[str, Any], progress: Progress):
    """The ``maneuvers`` step: a :class:`sim.maneuvers.ManeuverResult` for the plan's pre-op
    model (``previous["preop"]``) and post-op model (``previous["postop"]``)."""
    from sim.inverse import InverseOptions
    from sim.maneuvers import run_maneuvers
    from sim.muscles.model import builtin_field, builtin_sigma_max, voxel_model_from

    maneuvers, variants = maneuvers_of(inputs)
    progress(0.0, "pre-op muscle model")
    preop = voxel_model_from(previous["preop"].voxel, builtin_field(), builtin_sigma_max())
    options = InverseOptions(tolerance=inputs["inverse_tolerance_mm"] * MM)
    return run_maneuvers(preop, previous["postop"], maneuvers, variants, progress, options)


@dataclass(frozen=True)
class Evaluation:
    """A whole case run: ``name``, ``steps`` ((step name, normalised inputs), ...), ``values``
    (step name -> value), ``stages`` (stage -> seconds)."""

    name: str
    steps: tuple[tuple[str, dict], ...]
    values: dict[str, Any]
    stages: dict[str, float]


def with_element_volume(case: Mapping, element_volume_mm3: float) -> dict:
    """A copy of ``case`` whose pre-op, resection and post-op FE meshes use
    ``element_volume_mm3``."""
    if not (isinstance(element_volume_mm3, int | float) and element_volume_mm3 > 0):
        raise ValueError(f"element volume must be positive, got {element_volume_mm3!r} mm^3")
    if not isinstance(case, Mapping):
        raise ValueError("a case file must be a JSON object")
    out = copy.deepcopy(dict(case))
    for step in out.get("steps", []):
        if isinstance(step, dict) and step.get("step") in ("preop", "resection", "postop"):
            step.setdefault("inputs", {})["element_volume_mm3"] = float(element_volume_mm3)
    return out


def load_case(path: str | Path) -> dict:
    """A case file as a dict; ``ValueError`` naming the problem if it is not JSON."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8-sig"))  # a BOM (Windows editors)
    except FileNotFoundError:
        raise FileNotFoundError(f"no case file {str(path)!r}") from None
    except OSError as exc:  # a folder, no permission
        raise ValueError(f"cannot read case file {str(path)!r}: {exc.strerror or exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"case file {str(path)!r} is not valid JSON: {exc}") from None
    except RecursionError:  # the parser's own limit: about a thousand levels
        raise ValueError(
            f"case file {str(path)!r} nests its arrays or objects too deeply to be a case"
        ) from None


def planned_steps(case: Mapping, element_volume_mm3: float | None = None) -> list[tuple]:
    """The validated ``(step spec, inputs)`` of a case that an evaluation can run: the case
    file as it is, then with ``element_volume_mm3`` overriding its FE element volume, and
    reaching the ``maneuvers`` step; ``ValueError`` naming the first problem."""
    from app.session import SessionError, load_case_schema, validate_case
    from app.steps import registry

    try:
        planned = validate_case(case, registry(), load_case_schema())
        if element_volume_mm3 is not None:  # the case itself is valid; now the override
            planned = validate_case(
                with_element_volume(case, element_volume_mm3), registry(), load_case_schema()
            )
    except SessionError as exc:
        raise ValueError(exc.message) from None
    names = [spec.name for spec, _ in planned]
    if "maneuvers" not in names:
        raise ValueError(
            f"the case stops after step '{names[-1] if names else None}'; an evaluation needs "
            "every step up to 'maneuvers' (see cases/README.md)"
        )
    return planned


def evaluate_case(
    case: Mapping,
    element_volume_mm3: float | None = None,
    progress: Progress = _quiet,
) -> Evaluation:
    """Run every step of ``case`` (a case-file dict reaching the ``maneuvers`` step) with the
    step registry's computations; ``element_volume_mm3`` overrides the FE element volume.
    Raises ``ValueError`` naming the problem for a bad case (:func:`planned_steps`)."""
    planned = planned_steps(case, element_volume_mm3)
    names = [spec.name for spec, _ in planned]
    weights = [STAGE_WEIGHTS.get(n, 1.0) for n in names]
    total = sum(weights)
    values: dict[str, Any] = {}
    stages: dict[str, float] = {}
    done = 0.0
    for (spec, inputs), w in zip(planned, weights, strict=True):
        lo, hi = done / total, (done + w) / total

        def part(fraction, message="", frame=None, lo=lo, hi=hi, name=spec.name):
            progress(lo + (hi - lo) * float(fraction), f"{name}: {message}" if message else name)

        start = time.perf_counter()
        try:
            values[spec.name] = spec.compute(inputs, dict(values), part)
        except RuntimeError as exc:
            raise RuntimeError(f"step '{spec.name}': {exc}") from exc
        except ValueError as exc:  # a plan the step refuses (e.g. a folding volume)
            raise ValueError(f"step '{spec.name}': {exc}") from exc
        stages[spec.name] = time.perf_counter() - start
        done += w
    man = values["maneuvers"]
    stages["maneuvers_inverse"] = float(man.seconds["inverse"])
    stages["maneuvers_forward"] = float(man.seconds["forward"])
    progress(1.0, "done")
    return Evaluation(
        name=str(case.get("name", "")),
        steps=tuple((spec.name, inputs) for spec, inputs in planned),
        values=values,
        stages=stages,
    )


def _cm3(v: float) -> float:
    return float(v / CM3)


def warnings_of(values: Mapping[str, Any]) -> list[str]:
    """What to check before trusting a plan's prediction (``results.json``'s ``warnings``):
    the resection's (:func:`app.steps.resection.warnings_of`), the suture's
    (:func:`app.steps.suture.warnings_of`) and the maneuvers'
    (:func:`app.steps.maneuvers.warnings_of`)."""
    from app.steps import maneuvers as maneuvers_step
    from app.steps import resection as resection_step
    from app.steps import suture as suture_step

    return (
        resection_step.warnings_of(values["resection"])
        + suture_step.warnings_of(values["suture"])
        + maneuvers_step.warnings_of(values["maneuvers"])
    )


#: what results.json's travel quantities are (they are in it, for a reader without this code):
#: ``maneuvers`` holds the travelled distances, ``travel`` all three per maneuver and variant
MEASURES = {
    "travelled_distance_mm": "the tongue tip's travelled distance, mm: its displacement from "
    "its own rest position along the maneuver's direction (the pre-op target's), as the paper "
    "measured Figure 10; negative where the tip went the other way (results.json 'maneuvers')",
    "straight_line_mm": "the length of the tip's displacement from its rest position, mm",
    "off_direction_mm": "the displacement's part off the maneuver's direction, mm",
}


def results_of(
    name: str, steps: tuple[tuple[str, dict], ...], values: Mapping[str, Any], stages: Mapping
) -> dict:
    """The ``results.json`` dictionary of a plan's step values (see the module docstring)."""
    from app import __version__
    from app.steps.postop import postop_surface
    from app.steps.suture import sutured_surface
    from sim.maneuvers import with_fibrosis

    preop, resection = values["preop"], values["resection"]
    sutured, postop, man = values["suture"], values["postop"], values["maneuvers"]
    inputs = dict(steps)
    post_surface = postop_surface(postop)
    sutured_mesh = sutured_surface(sutured)
    fibrosis = {}
    for v in inputs["maneuvers"]["fibrosis_variants"]:
        variant = variant_of(v)
        model = with_fibrosis(postop, variant)
        fibrosis[variant.name] = {
            "extent_mm": float(v["extent_mm"]),
            "factor": float(v["factor"]),
            "element_count": int(model.fibrosis_count),
            "volume_cm3": _cm3(model.fibrosis_count * postop.voxel.element_volume),
        }
    man_json = man.to_json()
    side = resected_side(inputs["delineation"]["points_mm"])
    return {
        "case": name,
        "software_version": __version__,
        # (141 mm^3 comes back from m^3 as 141.00000000000014)
        "element_volume_mm3": float(f"{preop.voxel.element_volume / MM3:.12g}"),
        "plan": [{"step": s, "inputs": i} for s, i in steps],
        "warnings": warnings_of(values),
        "stages": {k: float(v) for k, v in stages.items()},
        "resection": {
            "original_volume_cm3": _cm3(resection.original_volume),
            "removed_volume_cm3": _cm3(resection.removed_volume),
            "remaining_volume_cm3": _cm3(resection.surface.volume),
            "surface_watertight": bool(resection.surface.is_watertight),
        },
        "suture": {
            "max_gap_mm": float(sutured.max_gap_m / MM),
            "self_intersections": int(sutured.self_intersections),
            "watertight": bool(sutured_mesh.is_watertight),
            "knot_count": int(sutured.knot_count),
            "volume_cm3": _cm3(sutured.volume),
        },
        "postop": {
            "preop_volume_cm3": _cm3(preop.surface.volume),
            "expected_volume_cm3": _cm3(preop.surface.volume - resection.removed_volume),
            "volume_cm3": _cm3(post_surface.volume),
            "watertight": bool(post_surface.is_watertight),
            "element_count": int(postop.voxel.mesh.element_count),
            "fe_volume_cm3": _cm3(postop.voxel.volume),
        },
        "fibrosis": fibrosis,
        "measures": MEASURES,
        "maneuvers": man_json["maneuvers"],
        "asymmetry": man_json["asymmetry"],
        "variants": man_json["variants"],
        "inverse": man_json["patterns"],
        "travel": man_json["travel"],
        "resected_side": side,
        "paper_comparison": paper_comparison(man_json["maneuvers"], side),
    }


def fibrosis_extents_mm(fibrosis_variants: list[dict], postop) -> list[float]:
    """The distinct fibrosis extents (mm) to draw: those of the maneuver variants, else the
    post-op step's own (none when that is 0)."""
    extents = sorted({float(v["extent_mm"]) for v in fibrosis_variants})
    if not extents and postop.fibrosis_extent > 0:
        extents = [postop.fibrosis_extent / MM]
    return extents


def _mm_views(values: Mapping[str, Any], fibrosis_variants: list[dict]) -> dict:
    """The report's shape pictures: title -> (vertices mm, faces, grey face mask)."""
    from app.steps.postop import fibrosis_faces
    from sim.maneuvers import FibrosisVariant, with_fibrosis

    preop, selection = values["preop"], values["delineation"]
    resection, postop = values["resection"], values["postop"]
    grey = np.zeros(len(preop.surface.faces), dtype=bool)
    grey[np.asarray(selection.faces)] = True
    views = {
        "pre-op (grey: delineated area)": (
            np.asarray(preop.surface.vertices) / MM,
            np.asarray(preop.surface.faces),
            grey,
        )
    }
    wound = np.zeros(len(resection.surface.faces), dtype=bool)
    wound[np.asarray(resection.wound_faces, dtype=np.int64)] = True
    views["after resection (grey: wound)"] = (
        np.asarray(resection.surface.vertices) / MM,
        np.asarray(resection.surface.faces),
        wound,
    )
    vm = postop.voxel
    for extent_mm in fibrosis_extents_mm(fibrosis_variants, postop):
        model = with_fibrosis(postop, FibrosisVariant(extent_mm * MM, 2.0))
        views[f"post-op (grey: fibrosis {extent_mm:g} mm)"] = (
            np.asarray(vm.surface_vertices) / MM,
            np.asarray(vm.surface_faces),
            fibrosis_faces(model),
        )
    return views


def meshes_of(values: Mapping[str, Any], fibrosis_variants: list[dict]) -> dict:
    """File name -> ``trimesh.Trimesh`` (m) of the surfaces written with the report."""
    from app.steps.postop import fibrosis_surface, postop_surface
    from app.steps.suture import sutured_surface
    from sim.maneuvers import FibrosisVariant, with_fibrosis

    postop = values["postop"]
    out = {
        "preop_surface.stl": values["preop"].surface,
        "resection_volume.stl": values["resection_volume"].mesh(),
        "resected_surface.stl": values["resection"].surface,
        "removed.stl": values["resection"].removed,
        "sutured_surface.stl": sutured_surface(values["suture"]),
        "postop_surface.stl": postop_surface(postop),
    }
    for extent_mm in fibrosis_extents_mm(fibrosis_variants, postop):
        model = with_fibrosis(postop, FibrosisVariant(extent_mm * MM, 2.0))
        out[f"fibrosis_{extent_mm:g}mm.stl"] = fibrosis_surface(model)
    return out


def report_html(results: Mapping, values: Mapping[str, Any]) -> str:
    """The self-contained report page (:func:`app.report.render_html`) with the shape pictures
    and the Figure-10 chart."""
    from app.report import findings_html, render_html, shapes_png, travel_chart_png

    variants = dict((s["step"], s["inputs"]) for s in results["plan"])["maneuvers"][
        "fibrosis_variants"
    ]
    images = {
        "Pre- and post-operative shapes; grey: delineated area, wound, fibrosis": shapes_png(
            _mm_views(values, variants), side=results.get("resected_side", "left")
        ),
        "Tongue-tip travelled distance in each maneuver's direction, per model variant "
        "(paper Figure 10)": (travel_chart_png(results["maneuvers"])),
    }
    page = render_html(results, images)
    findings = findings_html(results["paper_comparison"]["findings"])
    return page.replace("</body>", findings + "</body>")


def write_outputs(evaluation: Evaluation, out_dir: str | Path) -> dict[str, Path]:
    """Write report.html, results.json, results.csv and ``meshes/*.stl`` (mm) into
    ``out_dir`` (created if needed); returns name -> path. The time to write them is the
    ``report`` stage of results.json. Everything is written into a temporary folder inside
    ``out_dir`` first and then renamed into place, so a failure while writing (a full disk)
    leaves the folder's earlier files as they were."""
    from app.report import results_csv

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    stages = dict(evaluation.stages)
    results = results_of(evaluation.name, evaluation.steps, evaluation.values, stages)
    page = report_html(results, evaluation.values)
    variants = dict(evaluation.steps)["maneuvers"]["fibrosis_variants"]
    with tempfile.TemporaryDirectory(prefix=".glossplan-writing-", dir=out) as tmp:
        staged = Path(tmp)
        (staged / "meshes").mkdir()
        names = {}
        for name, mesh in meshes_of(evaluation.values, variants).items():
            scaled = mesh.copy()
            scaled.apply_scale(1.0 / MM)
            scaled.export(staged / "meshes" / name, file_type="stl")
            names[name] = Path("meshes") / name
        results["stages"]["report"] = time.perf_counter() - start
        (staged / "results.csv").write_text(results_csv(results), encoding="utf-8")
        (staged / "results.json").write_text(json.dumps(results, indent=2), encoding="utf-8")
        (staged / "report.html").write_text(page, encoding="utf-8")
        names.update({n: Path(n) for n in ("results.csv", "results.json", "report.html")})
        (out / "meshes").mkdir(exist_ok=True)
        for relative in names.values():
            os.replace(staged / relative, out / relative)
    return {name: out / relative for name, relative in names.items()}


def session_report(session) -> tuple[dict, str]:
    """``(results, report HTML)`` of a session whose plan reached the ``maneuvers`` step: the
    same report as ``glossplan evaluate``. Stages: what the values record (suture, inverse
    and forward simulations), since step times are not stored."""
    plan = session.plan()
    names = [s["step"] for s in plan["steps"]]
    if "maneuvers" not in names:
        raise ValueError("run the 'maneuvers' step first: the report needs its results")
    values = session.values("maneuvers")
    man = values["maneuvers"]
    stages = {
        "suture": float(values["suture"].seconds),
        "maneuvers_inverse": float(man.seconds["inverse"]),
        "maneuvers_forward": float(man.seconds["forward"]),
    }
    steps = tuple((s["step"], s["inputs"]) for s in plan["steps"])
    results = results_of(f"session {session.id}", steps, values, stages)
    return results, report_html(results, values)


PATIENT_LOSS_PERCENT = 30.0
"""The paper's patient lost about 30 % of the contralateral (left) and the downward
protrusion."""


def _variant_key(name: str) -> tuple[float, float] | None:
    """(extent mm, factor) of a fibrosis variant name such as ``7mm_x6``; None otherwise."""
    if "mm_x" not in name:
        return None
    extent, factor = name.split("mm_x")
    return float(extent), float(factor)


MIDLINE_MM = 3.0
"""A delineation whose mean y lies within this many mm of the midline has no resected side."""


def resected_side(points_mm) -> str:
    """``"right"``, ``"left"`` or ``"midline"``: the side of the delineation (its mean y, mm;
    y > 0 is the patient's right, the side of the ``_R`` muscles; within
    :data:`MIDLINE_MM` of y = 0, neither)."""
    y = float(np.mean(np.asarray(points_mm, dtype=float)[:, 1]))
    if abs(y) <= MIDLINE_MM:
        return "midline"
    return "right" if y > 0 else "left"


def paper_comparison(distances_mm: Mapping[str, Mapping[str, float]], side: str = "right") -> dict:
    """Which of the paper's qualitative findings (Patient case, Figure 10) the travelled
    distances (maneuver -> variant -> mm) reproduce, with the numbers: ``loss_percent``
    (maneuver -> variant -> % lost against the pre-op model) and ``findings`` (a list of
    ``{finding, reproduced, numbers}``). ``side``: the resected side (the paper's patient's
    was the right); the findings about the contralateral side are mirrored for a left one,
    and left out for a ``"midline"`` resection (they have no side to compare)."""
    if side not in ("left", "right", "midline"):
        raise ValueError(f"side must be 'left', 'right' or 'midline', got {side!r}")
    contra = {"right": "left", "left": "right"}.get(side, "")  # "" names no maneuver
    man = {m: dict(row) for m, row in distances_mm.items()}
    fib = sorted({k for row in man.values() for v in row if (k := _variant_key(v))})
    name = {k: f"{k[0]:g}mm_x{k[1]:g}" for k in fib}
    loss = {
        m: {v: 100.0 * (1.0 - d / row["preop"]) for v, d in row.items() if v != "preop"}
        for m, row in man.items()
        if row.get("preop", 0) > 0
    }
    findings = []
    stiff = [
        (m, name[a], name[b])
        for m in man
        for a in fib
        for b in fib
        if a[0] == b[0]
        and b[1] > a[1]
        and not any(a[1] < c[1] < b[1] and c[0] == a[0] for c in fib)
    ]
    wider = [
        (m, name[a], name[b]) for m in man for a in fib for b in fib if a[1] == b[1] and b[0] > a[0]
    ]
    for label, pairs in (("stiffness", stiff), ("extent", wider)):
        broken = [
            f"{m}: {a} {man[m][a]:.2f} < {b} {man[m][b]:.2f} mm"
            for m, a, b in pairs
            if man[m][b] > man[m][a] + 1e-6
        ]
        findings.append(
            {
                "finding": f"motion declines as the fibrosis {label} grows",
                "reproduced": bool(pairs) and not broken,
                "numbers": f"{len(pairs) - len(broken)} of {len(pairs)} pairs decline"
                + (f"; exceptions: {'; '.join(broken)}" if broken else ""),
            }
        )
    if fib and loss and contra:
        mean_loss = {m: float(np.mean([row[name[k]] for k in fib])) for m, row in loss.items()}
        ranked = sorted(mean_loss, key=mean_loss.get, reverse=True)
        findings.append(
            {
                "finding": f"the {contra} (contralateral) and downward protrusion are the most "
                "affected",
                "reproduced": set(ranked[:2]) == {contra, "down"},
                "numbers": "mean loss over the fibrosis variants: "
                + ", ".join(f"{m} {mean_loss[m]:.0f}%" for m in ranked),
            }
        )
    if contra in man and side in man and "postop" in man[contra]:
        # contralateral minus resected side: > 0 where the resected side is the shorter
        cs = {v: man[contra][v] - man[side][v] for v in man[contra] if v in man[side]}
        findings.append(
            {
                "finding": f"without fibrosis the post-op tongue moves less far to the resected "
                f"({side}) side than to the {contra}",
                "reproduced": cs["postop"] > 0,
                "numbers": f"post-op {contra} {man[contra]['postop']:.2f} mm, {side} "
                f"{man[side]['postop']:.2f} mm (pre-op {contra} - {side} "
                f"{cs.get('preop', 0):+.2f} mm)",
            }
        )
        # a reversal needs the asymmetry first: where the post-op tongue already moves less
        # far to the contralateral side, fibrosis reverses nothing (the report said "no
        # asymmetry" and "fibrosis reverses that asymmetry: yes" in one table)
        reversed_ = [name[k] for k in fib if cs[name[k]] < 0]
        findings.append(
            {
                "finding": f"fibrosis reverses that asymmetry ({contra} becomes the shorter side)",
                "reproduced": bool(fib) and cs["postop"] > 0 and len(reversed_) == len(fib),
                "numbers": f"{contra} - {side} < 0 in {len(reversed_)} of {len(fib)} fibrosis "
                "variants: "
                + ", ".join(f"{name[k]} {cs[name[k]]:+.2f} mm" for k in fib)
                + (
                    ""
                    if cs["postop"] > 0
                    else f"; without fibrosis {contra} - {side} is already "
                    f"{cs['postop']:+.2f} mm: no asymmetry to reverse"
                ),
            }
        )
    if fib and contra in loss and "down" in loss:
        closest = min(
            (name[k] for k in fib),
            key=lambda v: (
                abs(loss[contra][v] - PATIENT_LOSS_PERCENT)
                + abs(loss["down"][v] - PATIENT_LOSS_PERCENT)
            ),
        )
        spread = {
            m: (min(loss[m][name[k]] for k in fib), max(loss[m][name[k]] for k in fib))
            for m in (contra, "down")
        }
        findings.append(
            {
                "finding": f"the patient lost about {PATIENT_LOSS_PERCENT:.0f}% of the "
                f"contralateral ({contra}) and downward protrusion",
                "reproduced": abs(loss[contra][closest] - PATIENT_LOSS_PERCENT) <= 10
                and abs(loss["down"][closest] - PATIENT_LOSS_PERCENT) <= 10,
                "numbers": f"closest variant {closest}: {contra} {loss[contra][closest]:.0f}%, "
                f"down {loss['down'][closest]:.0f}%; over the variants: {contra} "
                f"{spread[contra][0]:.0f} to {spread[contra][1]:.0f}%, down "
                f"{spread['down'][0]:.0f} to {spread['down'][1]:.0f}%",
            }
        )
    return {"loss_percent": loss, "findings": findings}
