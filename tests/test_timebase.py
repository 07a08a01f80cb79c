"""GPS time bases: classification, conversion, and a named cause for every kind of mismatch."""

from __future__ import annotations

import numpy as np
import pytest

from forestslam.errors import TimeBaseError
from forestslam.io.timebase import (
    adjusted_standard_to_week_seconds,
    check_time_overlap,
    classify_time_values,
    count_outside,
    gps_week_of_adjusted_standard,
    week_seconds_to_adjusted_standard,
)

WEEK = 2417  # 2026-05-03 … 2026-05-09
WEEK_START_ADJ_S = WEEK * 604_800 - 1_000_000_000  # 461 801 600 s
SOW_S = 198_400.0  # Tuesday 07:06:40
ADJ_S = WEEK_START_ADJ_S + SOW_S  # 462 000 000 s


@pytest.mark.parametrize(
    "t_min, t_max, expected",
    [
        (0.0, 3600.0, "week_seconds"),
        (SOW_S, SOW_S + 3600, "week_seconds"),
        (600_000.0, 604_800.0, "week_seconds"),
        (ADJ_S, ADJ_S + 3600, "adjusted_standard"),
        (1.0e8, 1.0e8 + 10, "adjusted_standard"),
        (ADJ_S + 1e9, ADJ_S + 1e9 + 3600, "standard"),
        (-5.0, 100.0, "unknown"),
        (604_000.0, 605_000.0, "unknown"),  # straddles the end of the week
        (float("nan"), 1.0, "unknown"),
        (3e9, 3e9 + 1, "unknown"),
    ],
)
def test_classify_time_values(t_min, t_max, expected):
    assert classify_time_values(t_min, t_max) == expected


def test_classify_rejects_reversed_spans():
    with pytest.raises(ValueError, match="after"):
        classify_time_values(10.0, 5.0)


def test_week_seconds_and_adjusted_standard_convert_exactly():
    sow = np.array([SOW_S, SOW_S + 0.005, SOW_S + 1234.567891])
    adjusted = week_seconds_to_adjusted_standard(sow, WEEK)
    assert adjusted[0] == ADJ_S  # exact: 2417·604800 + 198400 − 1e9
    np.testing.assert_allclose(adjusted - ADJ_S, sow - SOW_S, rtol=0, atol=1e-7)
    back, week = adjusted_standard_to_week_seconds(adjusted)
    assert week == WEEK == gps_week_of_adjusted_standard(ADJ_S)
    np.testing.assert_allclose(back, sow, rtol=0, atol=1e-7)


def test_a_survey_across_the_end_of_the_week_stays_continuous():
    adjusted = WEEK_START_ADJ_S + 604_800.0 + np.array([-10.0, 0.0, 10.0])
    sow, week = adjusted_standard_to_week_seconds(adjusted)
    assert week == WEEK
    np.testing.assert_allclose(sow, [604_790.0, 604_800.0, 604_810.0])
    sow_next, week_next = adjusted_standard_to_week_seconds(adjusted, gps_week=WEEK + 1)
    np.testing.assert_allclose(sow_next, [-10.0, 0.0, 10.0])


@pytest.mark.parametrize("week", [-1, 2.5, True])
def test_conversion_needs_a_whole_non_negative_week(week):
    with pytest.raises(ValueError, match="gps_week"):
        week_seconds_to_adjusted_standard(0.0, week)


def test_count_outside_counts_nan_as_outside():
    assert count_outside(np.array([0.0, 1.0, 5.0, 10.0, 10.5, np.nan]), (1.0, 10.0)) == 3
    assert count_outside(np.array([]), (1.0, 10.0)) == 0


def test_full_and_partial_overlap_report_the_covered_fraction():
    full = check_time_overlap((ADJ_S, ADJ_S + 3600), (ADJ_S - 60, ADJ_S + 3700), n_points=1000, n_points_outside=0)
    assert full.cloud_fraction_covered == 1.0 and full.complete
    assert full.overlap_s == 3600.0 and full.n_points == 1000 and full.n_points_outside == 0
    assert full.cloud_time_type == full.trajectory_time_type == "adjusted_standard"

    partial = check_time_overlap((100.0, 200.0), (150.0, 400.0))
    assert partial.cloud_fraction_covered == pytest.approx(0.5)
    assert partial.overlap_span_s == (150.0, 200.0) and not partial.complete

    point = check_time_overlap((160.0, 160.0), (150.0, 400.0))
    assert point.cloud_fraction_covered == 1.0


def test_partial_overlap_below_the_required_fraction_raises():
    with pytest.raises(TimeBaseError, match=r"only 50\.0% .* below the required 90\.0%"):
        check_time_overlap((100.0, 200.0), (150.0, 400.0), min_overlap_fraction=0.9)


def _message(cloud, trajectory, **kw):
    with pytest.raises(TimeBaseError) as info:
        check_time_overlap(cloud, trajectory, cloud_name="scan.laz", trajectory_name="sbet.csv", **kw)
    return str(info.value)


def _suggested_offset(message):
    return float(message.split("io.time_offset_s) = ")[1].split(" s")[0])


CAUSES = [
    # (id, cloud span, trajectory span, cloud header type, words, offset that fixes it or None)
    (
        "cloud week seconds, trajectory adjusted",
        (SOW_S, SOW_S + 3600),
        (ADJ_S - 60, ADJ_S + 3700),
        "week_seconds",
        [
            "GPS week seconds",
            "adjusted standard GPS time",
            "GPS week 2417",
            "no constant offset",
            "week_seconds_to_adjusted_standard",
            "io.time_offset_s",
        ],
        -WEEK_START_ADJ_S,
    ),
    (
        "cloud adjusted, trajectory week seconds",
        (ADJ_S, ADJ_S + 3600),
        (SOW_S - 60, SOW_S + 3700),
        "adjusted_standard",
        ["trajectory is in GPS week seconds", "cloud in adjusted standard", "GPS week 2417"],
        WEEK_START_ADJ_S,
    ),
    (
        "cloud standard, trajectory adjusted",
        (ADJ_S + 1e9, ADJ_S + 1e9 + 3600),
        (ADJ_S - 60, ADJ_S + 3700),
        None,
        ["standard GPS time", "exactly 1e9 s", "+1000000000 s"],
        1e9,
    ),
    (
        "cloud adjusted, trajectory standard",
        (ADJ_S, ADJ_S + 3600),
        (ADJ_S + 1e9 - 60, ADJ_S + 1e9 + 3700),
        None,
        ["trajectory is in standard GPS time", "-1000000000 s"],
        -1e9,
    ),
    (
        "two hours of time zone",
        (ADJ_S, ADJ_S + 3600),
        (ADJ_S + 7200 - 60, ADJ_S + 7200 + 3700),
        None,
        ["time-zone shift of -2 h", "-7200 s", "±18 s"],
        -7200.0,
    ),
    ("leap seconds", (ADJ_S, ADJ_S + 10), (ADJ_S + 18, ADJ_S + 100), None, ["18 leap seconds", "-18 s"], -18.0),
    (
        "unrelated",
        (ADJ_S, ADJ_S + 3600),
        (ADJ_S + 86_400 * 3 + 11, ADJ_S + 86_400 * 3 + 500),
        None,
        ["apart", "same survey", "io.time_offset_s"],
        None,
    ),
    (
        "week seconds of another week",
        (SOW_S + 300_000, SOW_S + 303_600),
        (ADJ_S, ADJ_S + 3600),
        "week_seconds",
        ["GPS week 2417", "even within that week", "same survey"],
        None,
    ),
]


@pytest.mark.parametrize(
    "cloud, trajectory, cloud_type, words, offset", [c[1:] for c in CAUSES], ids=[c[0] for c in CAUSES]
)
def test_each_cause_of_disjoint_spans_is_named_with_its_fix(cloud, trajectory, cloud_type, words, offset):
    message = _message(cloud, trajectory, cloud_time_type=cloud_type)
    assert "scan.laz times" in message and "sbet.csv times" in message
    assert f"{cloud[0]:.3f}–{cloud[1]:.3f} s" in message and f"{trajectory[0]:.3f}–{trajectory[1]:.3f} s" in message
    for word in words:
        assert word in message, f"{word!r} not in {message!r}"
    if offset is not None:
        assert _suggested_offset(message) == offset
        fixed = (trajectory[0] + offset, trajectory[1] + offset)
        assert check_time_overlap(cloud, fixed).cloud_fraction_covered > 0.99


def test_a_header_bit_contradicting_the_values_is_reported():
    message = _message((SOW_S, SOW_S + 3600), (ADJ_S - 60, ADJ_S + 3700), cloud_time_type="adjusted_standard")
    assert "header declares adjusted standard GPS time, but the values look like GPS week seconds" in message
    assert "GPS week 2417" in message


@pytest.mark.parametrize("cloud, trajectory", [((10.0, 5.0), (0.0, 20.0)), ((0.0, np.inf), (0.0, 20.0))])
def test_invalid_spans_are_refused(cloud, trajectory):
    with pytest.raises(TimeBaseError, match="cloud time span"):
        check_time_overlap(cloud, trajectory)
