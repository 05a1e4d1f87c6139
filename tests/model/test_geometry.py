"""Place geometry: positives (distance, yaw, revisit time gap), negatives and the test-region split."""

from __future__ import annotations

import numpy as np
import pytest

from model.data.format import Region, Thresholds
from model.data.geometry import in_test_regions, non_negatives, positives, yaw_difference


def test_yaw_difference_wraps_around() -> None:
    assert yaw_difference(np.pi - 0.1, -np.pi + 0.1) == pytest.approx(0.2)
    assert yaw_difference(0.0, 2 * np.pi) == pytest.approx(0.0)
    assert yaw_difference(0.0, np.pi) == pytest.approx(np.pi)


def test_positives_respect_distance_and_yaw() -> None:
    db = np.array([[0.0, 0.0], [9.0, 0.0], [11.0, 0.0], [3.0, 0.0]])
    db_yaw = np.array([0.0, 0.4, 0.0, np.pi])  # the last one drives the other way
    result = positives(np.array([[0.0, 0.0]]), np.array([0.0]), db, db_yaw, Thresholds(positive_m=10, yaw_rad=0.5))
    assert result[0].tolist() == [0, 1]
    no_yaw = positives(np.array([[0.0, 0.0]]), np.array([0.0]), db, db_yaw, Thresholds(positive_m=10))
    assert no_yaw[0].tolist() == [0, 1, 3]


def test_revisit_rule_needs_older_samples() -> None:
    xy = np.zeros((3, 2))
    yaw = np.zeros(3)
    times = np.array([0.0, 5.0, 20.0])
    t = Thresholds(positive_m=20, yaw_rad=0.5, min_time_gap_s=10.0)
    result = positives(xy, yaw, xy, yaw, t, query_time_s=times, db_time_s=times)
    # Only the query at t=20 has a sample at least 10 s older (t=0 and t=5).
    assert [r.tolist() for r in result] == [[], [], [0, 1]]
    with pytest.raises(ValueError, match="time gap"):
        positives(xy, yaw, xy, yaw, t)


def test_non_negatives_and_empty_database() -> None:
    db = np.array([[0.0, 0.0], [24.0, 0.0], [26.0, 0.0]])
    assert non_negatives(np.zeros((1, 2)), db, 25.0)[0].tolist() == [0, 1]
    no_database = positives(np.zeros((2, 2)), np.zeros(2), np.zeros((0, 2)), np.zeros(0), Thresholds(positive_m=5))
    assert no_database[1].size == 0


def test_test_regions_mask() -> None:
    regions = (Region("a", 0, 10, 0, 10), Region("b", 100, 110, -5, 5))
    xy = np.array([[5.0, 5.0], [50.0, 0.0], [105.0, 0.0], [10.0, 10.0]])
    assert in_test_regions(xy, regions).tolist() == [True, False, True, True]
