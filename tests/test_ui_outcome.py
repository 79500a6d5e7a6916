"""The outcome panel's pieces: the travelled-distance table and the chart image."""

import json
import re

import numpy as np

from app.report import travel_chart_png
from app.ui.app import png_pixels, travel_table

DISTANCES = {
    "forward": {"preop": 12.04, "postop": 10.51, "fibrosis_7mm_x6": 9.96},
    "left": {"preop": 8.0, "postop": 5.25, "fibrosis_7mm_x6": 4.0},
}


def table_rows(html: str) -> list[list[str]]:
    """The cells of each row of an HTML table, header row first."""
    return [
        re.findall(r"<t[hd][^>]*>(.*?)</t[hd]>", r) for r in re.findall(r"<tr>(.*?)</tr>", html)
    ]


def test_table_has_one_row_per_variant_and_one_column_per_maneuver():
    """Variants as rows: nine of them as columns ran out of the panel (the stiffest fibrosis
    hidden); the table also scrolls sideways in its box."""
    table = travel_table(DISTANCES)
    assert "mm" in table.split("<table")[0] and "overflow-x:auto" in table
    rows = table_rows(table)
    assert rows[0] == ["variant", "forward", "left"]
    values = {r[0]: [float(c) for c in r[1:]] for r in rows[1:]}
    assert list(values) == ["preop", "postop", "fibrosis_7mm_x6"]
    np.testing.assert_allclose(values["postop"], [10.5, 5.2], atol=0.051)
    np.testing.assert_allclose([v[0] for v in values.values()], [12.0, 10.5, 10.0], atol=0.051)


def test_table_escapes_names():
    rows = table_rows(travel_table({"a<b": {"x&y": 1.0}}))
    assert rows == [["variant", "a&lt;b"], ["x&amp;y", "1.0"]]


def test_chart_decodes_to_an_rgb_image():
    pixels = png_pixels(travel_chart_png(DISTANCES))
    assert pixels.ndim == 3 and pixels.shape[2] == 3 and pixels.dtype == np.uint8
    assert pixels.shape[0] > 200 and pixels.shape[1] > 400
    assert pixels.reshape(-1, 3).std(axis=0).min() > 10  # bars, not a blank image


def test_a_file_that_is_no_plan_is_refused_in_words():
    """An image, an empty file, a deeply nested one or a foreign JSON file said "Expecting
    value: line 1 column 1 (char 0)", "'utf-8' codec can't decode byte 0x89", or raised."""
    import pytest

    from app.ui.app import read_plan_file

    for content in (b"", b"\x89PNG\r\n", b"[" * 100_000, b'{"steps": [}'):
        with pytest.raises(ValueError, match="x.json is not a glossplan plan file"):
            read_plan_file("x.json", content)
    with pytest.raises(ValueError, match='no "format" entry'):
        read_plan_file("x.json", b'{"steps": []}')
    case = {"format": "glossplan-case", "version": 1, "steps": []}
    assert read_plan_file("x.json", json.dumps(case).encode()) == case
    assert read_plan_file("x.json", b"\xef\xbb\xbf" + json.dumps(case).encode()) == case


def test_step_input_messages_name_the_panels_controls():
    from app.ui.app import in_panel_words

    said = "inputs of step 'resection_volume': apex_depth_mm: 100.0 is greater than the maximum"
    assert in_panel_words(said) == "Apex depth (mm): 100.0 is greater than the maximum"
    said = "inputs of step 'resection_volume': halfway_offsets_mm/3: [1, 2] is too long"
    assert in_panel_words(said) == "A dragged halfway vertex: [1, 2] is too long"
    for kept in (
        "inputs of step 'maneuvers': maneuvers: [] should be non-empty",  # no control of it
        "the selection encloses no area",
    ):
        assert in_panel_words(kept) == kept
