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
