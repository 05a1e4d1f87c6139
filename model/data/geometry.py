"""Place geometry shared by training, evaluation and converters: positives, negatives and the test split.

Positive: within `positive_m` metres, |yaw difference| below `yaw_rad` (when set) and, for revisit protocols
(KITTI), at least `min_time_gap_s` older than the query. Negative: farther than `negative_m`.
Samples between the two radii are neither (ignored by the triplet loss), as in PointNetVLAD/MinkLoc3D.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from model.data.format import PlaceDataset, Region, Thresholds


def yaw_difference(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    """Absolute angle between headings, wrapped to [0, pi]."""
    d = np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)) % (2 * np.pi)
    return np.minimum(d, 2 * np.pi - d)


def positives(
    query_xy: np.ndarray,
    query_yaw: np.ndarray,
    db_xy: np.ndarray,
    db_yaw: np.ndarray,
    thresholds: Thresholds,
    query_time_s: np.ndarray | None = None,
    db_time_s: np.ndarray | None = None,
) -> list[np.ndarray]:
    """For each query, the sorted database indices that are true positives."""
    query_xy = np.asarray(query_xy, dtype=np.float64).reshape(-1, 2)
    db_xy = np.asarray(db_xy, dtype=np.float64).reshape(-1, 2)
    if thresholds.min_time_gap_s is not None and (query_time_s is None or db_time_s is None):
        raise ValueError("these thresholds have a time gap: pass query_time_s and db_time_s")
    if len(db_xy) == 0:
        return [np.zeros(0, np.int64) for _ in range(len(query_xy))]
    near = cKDTree(db_xy).query_ball_point(query_xy, r=thresholds.positive_m)
    result = []
    for q, candidates in enumerate(near):
        idx = np.asarray(sorted(candidates), dtype=np.int64)
        keep = np.ones(len(idx), dtype=bool)
        if thresholds.yaw_rad is not None:
            keep &= yaw_difference(query_yaw[q], db_yaw[idx]) < thresholds.yaw_rad
        if thresholds.min_time_gap_s is not None:
            keep &= db_time_s[idx] <= query_time_s[q] - thresholds.min_time_gap_s
        result.append(idx[keep])
    return result


def non_negatives(query_xy: np.ndarray, db_xy: np.ndarray, negative_m: float) -> list[np.ndarray]:
    """For each query, the sorted database indices within `negative_m` (everything else is a negative)."""
    query_xy = np.asarray(query_xy, dtype=np.float64).reshape(-1, 2)
    db_xy = np.asarray(db_xy, dtype=np.float64).reshape(-1, 2)
    if len(db_xy) == 0:
        return [np.zeros(0, np.int64) for _ in range(len(query_xy))]
    return [np.asarray(sorted(c), dtype=np.int64) for c in cKDTree(db_xy).query_ball_point(query_xy, r=negative_m)]


def negative_mask(query_xy: np.ndarray, db_xy: np.ndarray, negative_m: float) -> np.ndarray:
    """Q x N bool: which database entries are negatives of each query (farther than `negative_m`)."""
    query_xy = np.asarray(query_xy, dtype=np.float64).reshape(-1, 2)
    mask = np.ones((len(query_xy), len(np.asarray(db_xy).reshape(-1, 2))), dtype=bool)
    for i, near in enumerate(non_negatives(query_xy, db_xy, negative_m)):
        mask[i, near] = False
    return mask


def in_test_regions(xy: np.ndarray, regions: tuple[Region, ...] | list[Region]) -> np.ndarray:
    """Boolean mask: which (northing, easting) rows fall inside any test region."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    mask = np.zeros(len(xy), dtype=bool)
    for region in regions:
        mask |= region.contains(xy[:, 0], xy[:, 1])
    return mask


def train_test_split(dataset: PlaceDataset,
                     runs: tuple[str, ...] | list[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Indices of training samples (outside every test region) and test samples (inside one), over `runs`."""
    runs = dataset.runs if runs is None else runs
    idx = np.concatenate([dataset.run_indices(r) for r in runs]) if runs else np.zeros(0, np.int64)
    inside = in_test_regions(dataset.positions(idx), dataset.header.test_regions)
    return idx[~inside], idx[inside]


def query_database(dataset: PlaceDataset, query_run: str, database_run: str) -> tuple[np.ndarray, np.ndarray]:
    """Evaluation selection for one ordered pair of runs: queries are the query run's samples inside the test
    regions, the database is the whole database run (PointNetVLAD/Oxford protocol)."""
    _, queries = train_test_split(dataset, [query_run])
    return queries, dataset.run_indices(database_run)
