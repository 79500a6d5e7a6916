"""The patient report: a self-contained HTML page (images inlined as base64 PNG), plus CSV.

Input is the ``results`` dictionary that ``glossplan evaluate`` writes to results.json
(millimetres, labelled), so the report can be rebuilt from a saved results.json alone. The
stylesheet is ``static/report.css`` in the project's top-level ``static/`` folder, inlined.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path

import numpy as np

STATIC_DIR = Path(__file__).resolve().parents[1] / "static"
"""The project's UI and report assets (installed with ``pip install -e .``, as the README and
the Dockerfile do)."""


@lru_cache(maxsize=1)
def report_css() -> str:
    """The report's stylesheet, ``static/report.css``."""
    path = STATIC_DIR / "report.css"
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise FileNotFoundError(
            f"the report stylesheet {path} is missing: install glossplan from its source "
            "folder (pip install -e .), which holds static/"
        ) from exc


def _figure(**kwargs):
    """A matplotlib Figure on the Agg canvas, without pyplot's global state, so reports can
    be drawn from several worker threads at once."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


def variant_colour(variant: str):
    """The chart colour of a model variant, the same in every chart: pre-op dark grey, post-op
    without fibrosis blue, the paper's fibrosis variants orange (7 mm) and purple (14 mm),
    darker the stiffer; None for any other variant."""
    from matplotlib import colormaps

    if variant == "preop":
        return "0.25"
    if variant == "postop":
        return "tab:blue"
    for extent, ramp in (("7", "Oranges"), ("14", "Purples")):
        for i, factor in enumerate(("6", "12", "24")):
            if variant == f"{extent}mm_x{factor}":
                return colormaps[ramp](0.45 + 0.25 * i)
    return None


def travel_chart_png(
    maneuvers: Mapping[str, Mapping[str, float]],
    figsize: tuple[float, float] = (9, 4.2),
    legend_columns: int = 4,
) -> bytes:
    """Grouped bar chart of the tip's travelled distance in each maneuver's direction (mm) per
    maneuver and model variant (the paper's Figure 10); ``figsize`` in inches (the report's
    default; the UI's panel takes a narrower one, so that its words stay readable at the
    panel's width)."""
    from matplotlib import colormaps

    names = list(maneuvers)
    variants = list(next(iter(maneuvers.values()))) if names else []
    fig = _figure(figsize=figsize)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / max(len(variants), 1)
    others = [v for v in variants if variant_colour(v) is None]
    greens = colormaps["Greens"]
    for k, variant in enumerate(variants):
        values = [maneuvers[m].get(variant, np.nan) for m in names]
        colour = variant_colour(variant)
        if colour is None:  # another variant (the planned fibrosis): greens, in order
            colour = greens(0.45 + 0.45 * others.index(variant) / max(len(others) - 1, 1))
        ax.bar(
            np.arange(len(names)) + (k - (len(variants) - 1) / 2) * width,
            values,
            width,
            label=variant,
            color=colour,
        )
    ax.set_xticks(np.arange(len(names)), names)
    ax.set_ylabel("tip's travel in the maneuver's direction (mm)")
    ax.set_title("Predicted mobility per maneuver and model variant")
    ax.legend(fontsize=9, ncol=legend_columns, loc="upper center", bbox_to_anchor=(0.5, -0.1))
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)


def shapes_png(
    views: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]], side: str = "left"
) -> bytes:
    """Side-by-side renderings of surfaces: ``views`` maps a title to (vertices mm (V, 3),
    faces (F, 3), optional per-face bool mask drawn grey, e.g. fibrosis or resection), seen
    from the tongue's ``side`` (``"right"``: y > 0; else the left), lit from that side, so
    that a wound there is in view."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    toward = 1.0 if side == "right" else -1.0  # the viewer's side, along y
    fig = _figure(figsize=(4.5 * len(views), 4.5))
    for i, (title, (v, f, grey)) in enumerate(views.items()):
        ax = fig.add_subplot(1, len(views), i + 1, projection="3d")
        tri = v[f]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        light = np.clip(normals @ np.array([-0.4, 0.5 * toward, 0.75]), 0.15, 1.0)[:, None]
        base = np.where(
            (grey if grey is not None else np.zeros(len(f), bool))[:, None],
            np.array([[0.55, 0.55, 0.55]]),
            np.array([[0.85, 0.45, 0.45]]),
        )
        ax.add_collection3d(Poly3DCollection(tri, facecolors=base * light, linewidths=0))
        lo, hi = v.min(axis=0), v.max(axis=0)
        c, r = (lo + hi) / 2, (hi - lo).max() / 2
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_zlim(c[2] - r, c[2] + r)
        ax.view_init(elev=25, azim=60 * toward)
        ax.set_title(title)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
    return _png(fig)


#: results.csv's columns after maneuver and variant: the travelled distance (in the maneuver's
#: direction), the tip's straight-line displacement, its deviation off the maneuver's
#: direction, and the final tip position (all mm)
CSV_QUANTITIES = (
    "travelled_distance_mm",
    "straight_line_mm",
    "off_direction_mm",
    "tip_x_mm",
    "tip_y_mm",
    "tip_z_mm",
)


def _travel_row(travel: Mapping | None) -> list[str]:
    """The displacement, deviation and tip columns of one maneuver and variant (empty without
    details)."""
    if not travel:
        return [""] * (len(CSV_QUANTITIES) - 1)
    parts = [travel["straight_line_mm"], travel["off_direction_mm"], *travel["tip_mm"]]
    return [f"{v:.4f}" for v in parts]


def results_csv(results: Mapping) -> str:
    """One row per maneuver and variant: travelled distance in the maneuver's direction, the
    tip's straight-line displacement, its deviation off the direction and the final tip
    position, mm (the last five from ``results["travel"]``, left empty where it has no
    entry)."""
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(["maneuver", "variant", *CSV_QUANTITIES])
    travel = results.get("travel", {})
    for maneuver, per_variant in results["maneuvers"].items():
        for variant, distance in per_variant.items():
            detail = travel.get(maneuver, {}).get(variant)
            writer.writerow([maneuver, variant, f"{distance:.4f}", *_travel_row(detail)])
    return out.getvalue()


def _direction_tables(results: Mapping, variants: list[str]) -> str:
    """Two tables of the tip's straight-line displacement and its deviation off each
    maneuver's direction (mm), or nothing when ``results`` has no ``travel`` details."""
    travel = results.get("travel")
    if not travel:
        return ""
    html_parts = []
    for key, title in (
        ("straight_line_mm", "Straight-line displacement of the tip (mm)"),
        ("off_direction_mm", "Deviation off the maneuver's direction (mm)"),
    ):
        rows = [
            [m] + [f"{travel[m][v][key]:.1f}" if v in travel[m] else "" for v in variants]
            for m in travel
        ]
        html_parts.append(f"<h2>{title}</h2>\n{_table(rows, ['maneuver'] + variants)}")
    return (
        "\n".join(html_parts)
        + '\n<p class="note">The travelled distance is how far the tip moves in the '
        "maneuver's direction from its own rest position, as the paper measured it. A tip that "
        "moves crooked also deviates off that direction: its straight-line displacement is "
        "then longer than its travelled distance.</p>"
    )


def _signed(value: float) -> str:
    """+1.2 / -1.2 mm to one decimal, and 0.0 for what rounds to zero (not -0.0)."""
    text = f"{value:+.1f}"
    return "0.0" if float(text) == 0.0 else text


FINE_ELEMENT_VOLUME_MM3 = 16.0
"""The paper's finest element volume, mm^3, at which its evaluation ran."""


def coarse_mesh_note(element_volume_mm3) -> str | None:
    """What a surgeon must know of results on elements coarser than the paper's 16 mm^3, or
    None for 16 mm^3 and finer (or an unknown size). The numbers are the element-size
    study's (README, ``benchmarks/results/element_size_2026-12-20.csv``): the largest
    difference of one muscle's tip displacement from 16 mm^3."""
    try:
        v = float(element_volume_mm3)
    except (TypeError, ValueError):
        return None
    if not v > FINE_ELEMENT_VOLUME_MM3 + 1e-9:
        return None
    return (
        f"Coarse mesh ({v:g} mm³ elements): one muscle moves the tongue tip up to 2.4 mm "
        "differently at 39 mm³ than at 16 mm³, and up to 3.7 mm at 141 mm³ (the element-size "
        "study), so read these results for the direction of the effects and the workflow; "
        "for millimetres, plan on 16 mm³ elements, as the paper did"
    )


def _warnings_html(warnings: list[str]) -> str:
    """A box listing what to check in this prediction, or nothing."""
    if not warnings:
        return ""
    items = "".join(f"<li>{html.escape(w)}</li>" for w in warnings)
    return f'<div class="warnings"><b>Check before use:</b><ul>{items}</ul></div>'


def _coarse_html(element_volume_mm3) -> str:
    note = coarse_mesh_note(element_volume_mm3)
    return "" if note is None else f'<div class="warnings coarse"><b>{html.escape(note)}.</b></div>'


def _table(rows: list[list[str]], header: list[str]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _img(png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def render_html(results: Mapping, images: Mapping[str, bytes]) -> str:
    """The self-contained report page. ``images`` maps a caption to PNG bytes."""
    man = results["maneuvers"]
    variants = list(next(iter(man.values()))) if man else []
    travel_rows = [[m] + [f"{man[m][v]:.1f}" for v in variants] for m in man]
    asym = results.get("asymmetry", {})
    asym_rows = [
        [v, f"{a['left_mm']:.1f}", f"{a['right_mm']:.1f}", _signed(a["left_minus_right_mm"])]
        for v, a in asym.items()
    ]
    stage_rows = [[k, f"{s:.1f}"] for k, s in results.get("stages", {}).items()]
    checks = []
    for section in ("resection", "suture", "postop"):
        for key, value in results.get(section, {}).items():
            if isinstance(value, float):
                value = f"{value:.3f}"
            checks.append([section, key, value])
    plan_rows = _plan_rows(results.get("plan", []))
    figures = "".join(
        f"<figure>{_img(png, cap)}<figcaption>{html.escape(cap)}</figcaption></figure>"
        for cap, png in images.items()
    )
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>glossplan report: {html.escape(str(results.get("case", "")))}</title>
<style>
{report_css()}</style></head><body>
<h1>Predicted tongue mobility after partial glossectomy</h1>
<p class="note">Case <b>{html.escape(str(results.get("case", "")))}</b>, glossplan
{html.escape(str(results.get("software_version", "")))}, element volume
{results.get("element_volume_mm3", "")} mm&sup3;. A biomechanical prediction to support
counselling, not a measurement. Model: Buchaillard et al. 2009 tongue (ArtiSynth Models),
method after Voskuilen et al. 2019.</p>
{_warnings_html(results.get("warnings", []))}
{_coarse_html(results.get("element_volume_mm3"))}
{figures}
<h2>Tongue-tip travelled distance in the maneuver's direction (mm)</h2>
{_table(travel_rows, ["maneuver"] + variants)}
{_direction_tables(results, variants)}
<h2>Left-right asymmetry (mm)</h2>
{_table(asym_rows, ["variant", "left", "right", "left - right"])}
<h2>Checks</h2>
{_table(checks, ["stage", "quantity", "value"])}
<h2>Time per stage (s)</h2>
{_table(stage_rows, ["stage", "seconds"])}
<h2>Plan parameters</h2>
{_table(plan_rows, ["step", "input", "value"])}
</body></html>
"""


def _plan_rows(plan) -> list[list[str]]:
    """One row per recorded input of each step of the plan (``results["plan"]``: a list of
    ``{step, inputs}``): its name and its value as compact JSON, numbers to 4 significant
    digits, long values cut at 300 characters."""
    rows = []
    for record in plan if isinstance(plan, list) else []:
        for key, value in (record.get("inputs") or {}).items():
            text = json.dumps(_rounded(value), ensure_ascii=False)
            if len(text) > 300:
                text = text[:299] + "…"
            rows.append([str(record.get("step", "")), str(key), text])
    return rows


def _rounded(value):
    if isinstance(value, float):
        return float(f"{value:.4g}")
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return value


def findings_html(findings: list[Mapping]) -> str:
    """A section comparing the prediction with the paper's findings: ``findings`` is a list of
    ``{finding, reproduced (bool), numbers}`` (``paper_comparison`` in results.json)."""
    rows = [[f["finding"], "yes" if f["reproduced"] else "no", f["numbers"]] for f in findings]
    return (
        "<h2>Compared with the paper's patient case</h2>\n"
        + _table(rows, ["finding (Voskuilen et al. 2019)", "reproduced", "numbers"])
        + "\n"
    )
