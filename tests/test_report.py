"""The HTML report is self-contained and shows every maneuver and variant."""

import csv
import io

import numpy as np
import trimesh

from app.report import render_html, report_css, results_csv, shapes_png, travel_chart_png


def _results():
    variants = ["preop", "postop", "7mm_x6", "14mm_x24"]
    maneuvers = {
        m: {v: 10.0 - i for i, v in enumerate(variants)}
        for m in ("forward", "up", "down", "left", "right")
    }
    return {
        "case": "demo",
        "software_version": "0.1.0",
        "element_volume_mm3": 141,
        "maneuvers": maneuvers,
        "asymmetry": {
            v: {"left_mm": 9.0, "right_mm": 8.0, "left_minus_right_mm": 1.0} for v in variants
        },
        "stages": {"resection": 0.5, "suture": 3.0},
        "resection": {"removed_volume_cm3": 1.2, "surface_watertight": True},
        "plan": {"fibrosis": [7, 6]},
    }


def test_csv_has_one_row_per_maneuver_and_variant():
    rows = list(csv.DictReader(io.StringIO(results_csv(_results()))))
    assert len(rows) == 5 * 4
    np.testing.assert_allclose(float(rows[1]["travelled_distance_mm"]), 9.0)
    assert rows[1]["straight_line_mm"] == "" and rows[1]["tip_z_mm"] == ""  # no details


def test_csv_and_page_give_the_displacement_and_deviation_where_given():
    results = _results()
    results["travel"] = {
        "forward": {
            "postop": {
                "rest_tip_mm": [57.0, 0.0, 95.0],
                "tip_mm": [50.0, 1.5, 93.0],
                "travelled_distance_mm": 9.0,
                "straight_line_mm": 9.34,
                "off_direction_mm": 2.5,
            }
        }
    }
    csv_rows = csv.DictReader(io.StringIO(results_csv(results)))
    rows = {(r["maneuver"], r["variant"]): r for r in csv_rows}
    row = rows[("forward", "postop")]
    np.testing.assert_allclose(
        [float(row[k]) for k in ("straight_line_mm", "off_direction_mm")], [9.34, 2.5]
    )
    np.testing.assert_allclose([float(row[f"tip_{a}_mm"]) for a in "xyz"], [50.0, 1.5, 93.0])
    assert rows[("forward", "preop")]["off_direction_mm"] == ""
    page = render_html(results, {})
    assert "Straight-line displacement of the tip (mm)" in page
    assert "<td>9.3</td>" in page and "<td>2.5</td>" in page  # (no other table has them)


def test_html_is_self_contained():
    ico = trimesh.creation.icosphere(subdivisions=1, radius=20.0)
    images = {
        "chart": travel_chart_png(_results()["maneuvers"]),
        "shapes": shapes_png(
            {
                "pre-op": (ico.vertices, ico.faces, None),
                "post-op": (ico.vertices, ico.faces, np.arange(len(ico.faces)) % 2 == 0),
            }
        ),
    }
    page = render_html(_results(), images)
    assert page.count("data:image/png;base64,") == 2
    assert report_css().strip() in page and "<link" not in page  # static/report.css, inlined
    assert "http://" not in page and "https://" not in page and "<script" not in page
    for word in ("forward", "left", "14mm_x24", "0.1.0", "removed_volume_cm3"):
        assert word in page
    for png in images.values():
        assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_page_lists_warnings_only_when_there_are_some():
    results = _results()
    assert 'class="warnings"' not in render_html(results, {})
    results["warnings"] = ["maneuver 'up': the pre-op tongue does not reach its target <x>"]
    page = render_html(results, {})
    assert 'class="warnings"' in page and "does not reach its target &lt;x&gt;" in page


def test_charts_can_be_drawn_from_several_threads_at_once():
    from concurrent.futures import ThreadPoolExecutor

    maneuvers = _results()["maneuvers"]
    with ThreadPoolExecutor(max_workers=4) as pool:
        pngs = list(pool.map(lambda _: travel_chart_png(maneuvers), range(8)))
    assert all(p[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    assert len({len(p) for p in pngs}) == 1  # identical drawings


def test_plan_parameters_are_a_table_of_each_steps_inputs():
    """The report listed the plan as a Python dict dump ({'step': 'preop', ... None, True})."""
    results = _results()
    results["plan"] = [
        {"step": "preop", "inputs": {"element_volume_mm3": 141.0}},
        {"step": "delineation", "inputs": {"points_mm": [[88.42491, 18.591, 103.6884]] * 40}},
        {"step": "suture", "inputs": {"force_n": 0.3, "unload_gravity": True, "x": None}},
    ]
    page = render_html(results, {})
    plan = page[page.index("<h2>Plan parameters</h2>") :]
    assert "<td>preop</td><td>element_volume_mm3</td><td>141.0</td>" in plan
    assert "<td>suture</td><td>unload_gravity</td><td>true</td>" in plan
    assert "<td>suture</td><td>x</td><td>null</td>" in plan
    assert "[[88.42, 18.59, 103.7]" in plan and "…" in plan  # rounded, cut
    assert "True" not in plan and "None" not in plan and "{&#x27;" not in plan


def test_shapes_are_seen_from_the_resected_side():
    """The patient case's wound is on the right (y > 0); seen from the left, as every
    picture was, it was hidden behind the tongue."""
    import io as _io

    from matplotlib import image

    ball = trimesh.creation.icosphere(subdivisions=3, radius=30.0)
    centres = ball.triangles_center
    grey = centres[:, 1] > 10.0  # a patch on the right side only
    view = {"ball": (np.asarray(ball.vertices), np.asarray(ball.faces), grey)}

    def grey_pixels(side: str) -> int:
        rgb = image.imread(_io.BytesIO(shapes_png(view, side=side)))[..., :3]
        spread = rgb.max(axis=2) - rgb.min(axis=2)  # grey: no colour; the tongue is red
        return int(np.sum((spread < 0.02) & (rgb.mean(axis=2) > 0.1) & (rgb.mean(axis=2) < 0.7)))

    right, left = grey_pixels("right"), grey_pixels("left")
    assert right > 2000 and right > 3 * left, (right, left)  # (the axes are grey too)


def test_a_variant_keeps_its_colour_whatever_the_other_variants():
    """Colours went by position: the planned 10mm_x12 took the yellow that meant 14mm_x24
    in a chart of the paper's variants alone."""
    from app.report import variant_colour

    paper = ["preop", "postop"] + [f"{e}mm_x{f}" for e in (7, 14) for f in (6, 12, 24)]
    colours = [variant_colour(v) for v in paper]
    assert None not in colours and len({str(c) for c in colours}) == len(paper)
    assert variant_colour("10mm_x12") is None  # drawn from another palette, in order
    # darker the stiffer, within one extent
    light = [np.mean(variant_colour(f"14mm_x{f}")[:3]) for f in (6, 12, 24)]
    assert light[0] > light[1] > light[2]
    for variants in (paper, paper[:3] + ["10mm_x12"] + paper[3:]):
        png = travel_chart_png({"up": {v: 5.0 for v in variants}})
        assert png.startswith(b"\x89PNG")


def test_results_on_a_coarse_mesh_say_what_they_are_good_for():
    """At 141 mm^3 the report showed only "element volume 141.0 mm³": nothing told the surgeon
    that millimetres there are mesh error of up to a few mm (the element-size study)."""
    from app.report import coarse_mesh_note

    results = _results()
    page = render_html(results, {})
    assert 'class="warnings coarse"' in page and "Coarse mesh (141 mm³ elements)" in page
    assert "plan on 16 mm³ elements" in page
    for fine in (16, 16.0, 8, None, "?"):
        assert coarse_mesh_note(fine) is None, fine
        assert "coarse" not in render_html({**results, "element_volume_mm3": fine}, {})
    assert "up to 3.7 mm at 141" in coarse_mesh_note(39)
