"""Lengths, angles and times as the window writes them."""

from __future__ import annotations

from wednesday_gui import fmt


def test_lengths_in_metres_switch_to_millimetres_below_one_metre() -> None:
    assert fmt.length(0.0142) == "14.2 mm" and fmt.length(2.871) == "2.871 m"
    assert fmt.length(None) == "–" and fmt.length(float("nan")) == "–"
    assert fmt.length(12.5, "mm") == "12.5 mm" and fmt.length(3.25, "us-ft") == "3.25 us-ft"


def test_lengths_side_by_side_share_their_unit() -> None:
    assert fmt.length(0.0142, like=2.871) == "0.014 m"
    assert fmt.length(2.871, like=0.5) == "2871.0 mm"
    assert fmt.length(0.0142, "mm", like=2000.0) == "0.0142 mm"  # other units are never rescaled


def test_colour_bar_labels_have_the_decimals_their_steps_need() -> None:
    assert fmt.bar_format(56.7, 5) == "%.0f"  # mm: 0, 14, 28, ...
    assert fmt.bar_format(0.19, 5) == "%.3f"  # ft: 0, 0.048, 0.095, ... (all "0" before)
    assert fmt.bar_format(1.0, 5) == "%.2f" and fmt.bar_format(0.0, 5) == "%.0f"
    assert fmt.bar_format(float("nan"), 5) == "%.0f"


def test_lengths_in_other_units_are_plain_numbers() -> None:
    """No exponent notation in a table cell (a tree edge's 1.961e-16 ft, 1.235e+04 mm)."""
    assert fmt.length_value(1.961e-16, "ft") == "0" and fmt.length_value(-1e-9, "ft") == "0"
    assert fmt.length_value(12345.0, "mm") == "12345" and fmt.length_value(123456.7, "mm") == "123457"
    assert fmt.length_value(0.04831, "ft") == "0.0483" and fmt.length_value(22.8, "cm") == "22.8"
    assert fmt.length(-0.25, "in") == "-0.25 in" and fmt.length(0.0, "ft") == "0 ft"
