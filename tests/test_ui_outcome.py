"""The outcome panel's pieces: the travelled-distance table and the chart image."""

import numpy as np

from app.report import travel_chart_png
from app.ui.app import png_pixels, travel_table

DISTANCES = {
    "forward": {"preop": 12.04, "postop": 10.51, "fibrosis_7mm_x6": 9.96},
    "left": {"preop": 8.0, "postop": 5.25, "fibrosis_7mm_x6": 4.0},
}


def test_table_has_one_row_per_maneuver_and_one_column_per_variant():
    lines = travel_table(DISTANCES).splitlines()
    assert "mm" in lines[0]
    header = [c.strip() for c in lines[2].strip("|").split("|")]
    assert header == ["maneuver", "preop", "postop", "fibrosis_7mm_x6"]
    rows = {r.strip("|").split("|")[0].strip(): r for r in lines[4:]}
    assert set(rows) == {"forward", "left"}
    values = [float(c) for c in rows["forward"].strip("|").split("|")[1:]]
    np.testing.assert_allclose(values, [12.0, 10.5, 10.0], atol=0.051)


def test_chart_decodes_to_an_rgb_image():
    pixels = png_pixels(travel_chart_png(DISTANCES))
    assert pixels.ndim == 3 and pixels.shape[2] == 3 and pixels.dtype == np.uint8
    assert pixels.shape[0] > 200 and pixels.shape[1] > 400
    assert pixels.reshape(-1, 3).std(axis=0).min() > 10  # bars, not a blank image
