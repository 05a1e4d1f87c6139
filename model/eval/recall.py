"""Retrieval evaluation: Recall@N (N = 1..25) and Recall@1%, per run pair, averaged, and per condition pair.

Conventions (PointNetVLAD / Cattaneo et al. protocol, as the paper uses it), tested in tests/model/test_metrics.py:
- Exact nearest-neighbour search by Euclidean distance; ties (equal computed distances) go to the lower
  database index, so rankings are reproducible.
- A query is a hit at N when any of its N nearest database entries is a true positive (geometry.positives
  under the eval thresholds: distance, |yaw difference|, and for revisit protocols the minimum time gap).
- Recall@1% uses N = K = max(round(N_db / 100), 1), halves rounding up (N_db = 250 -> K = 3), computed in
  integers so it never depends on floating-point or banker's rounding.
- Queries without any true positive in the database are SKIPPED: they count neither as hits nor as misses,
  and the number skipped is reported next to the number evaluated.
- Recalls are percentages. Over run pairs the mean is unweighted (each ordered pair counts once, as in
  PointNetVLAD's evaluation); pairs without any evaluated query are left out of the mean and listed.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from common import report
from model.data.format import PlaceDataset, Thresholds
from model.data.geometry import in_test_regions, positives
from model.errors import VxpError

MAX_N = 25
_QUERY_CHUNK = 256  # queries ranked at once: bounds the chunk x N_db distance matrix


def one_percent_k(num_database: int) -> int:
    """K of Recall@1%: max(round(N_db / 100), 1) with halves rounding up."""
    return max((num_database + 50) // 100, 1)


def rank_database(query_descriptors: np.ndarray, database_descriptors: np.ndarray, top: int) -> np.ndarray:
    """Q x min(top, N_db) database rows, nearest first by Euclidean distance; ties go to the lower index."""
    q = np.asarray(query_descriptors, dtype=np.float64)
    db = np.asarray(database_descriptors, dtype=np.float64)
    if q.ndim != 2 or db.ndim != 2 or q.shape[1] != db.shape[1]:
        raise VxpError(f"query and database descriptors must be N x D with the same D, got {q.shape} and {db.shape}")
    top = min(top, len(db))
    db_sq = (db * db).sum(axis=1)
    ranks = []
    for start in range(0, len(q), _QUERY_CHUNK):
        chunk = q[start : start + _QUERY_CHUNK]
        # Squared distances rank like distances; a stable sort keeps equal distances in index order.
        d2 = (chunk * chunk).sum(axis=1, keepdims=True) - 2.0 * chunk @ db.T + db_sq
        ranks.append(np.argsort(d2, axis=1, kind="stable")[:, :top])
    return np.concatenate(ranks) if ranks else np.zeros((0, top), np.int64)


@dataclass
class Recall:
    """Recall of one query set against one database (percent; nan when no query could be evaluated)."""

    recall_at: np.ndarray  # recall_at[n - 1] = Recall@n, n = 1..max_n
    recall_at_1_percent: float
    one_percent_k: int
    num_evaluated: int
    num_skipped: int
    query_rows: np.ndarray  # the evaluated queries' rows in the query arrays
    top1: np.ndarray  # per evaluated query: the database row ranked first
    hit_at_1: np.ndarray  # per evaluated query: is that row a true positive


def retrieval_recall(
    query_descriptors: np.ndarray,
    database_descriptors: np.ndarray,
    true_positives: Sequence[np.ndarray],
    max_n: int = MAX_N,
) -> Recall:
    """Recall@1..max_n and Recall@1% given each query's true-positive database rows."""
    if len(true_positives) != len(query_descriptors):
        raise VxpError(f"{len(true_positives)} true-positive lists for {len(query_descriptors)} queries")
    k = one_percent_k(len(database_descriptors))
    rows = np.array([i for i, p in enumerate(true_positives) if len(p)], dtype=np.int64)
    if len(rows) == 0:
        empty = np.zeros(0, np.int64)
        return Recall(np.full(max_n, np.nan), float("nan"), k, 0, len(true_positives), empty, empty, empty.astype(bool))
    depth = max(max_n, k)
    ranking = rank_database(np.asarray(query_descriptors)[rows], database_descriptors, depth)
    # hits[j, r]: the entry at rank r is a true positive; the running "or" gives a hit within the top r + 1.
    hits = np.stack([np.isin(ranking[j], true_positives[q]) for j, q in enumerate(rows)])
    within = np.logical_or.accumulate(hits, axis=1)
    # Beyond N_db every entry has been retrieved: Recall@n stays at Recall@N_db.
    rates = 100.0 * within[:, np.minimum(np.arange(depth), within.shape[1] - 1)].mean(axis=0)
    return Recall(
        recall_at=rates[:max_n],
        recall_at_1_percent=float(rates[k - 1]),
        one_percent_k=k,
        num_evaluated=len(rows),
        num_skipped=len(true_positives) - len(rows),
        query_rows=rows,
        top1=ranking[:, 0],
        hit_at_1=hits[:, 0],
    )


def evaluate_retrieval(
    query_descriptors: np.ndarray,
    query_xy: np.ndarray,
    query_yaw: np.ndarray,
    database_descriptors: np.ndarray,
    database_xy: np.ndarray,
    database_yaw: np.ndarray,
    thresholds: Thresholds,
    query_time_s: np.ndarray | None = None,
    database_time_s: np.ndarray | None = None,
    max_n: int = MAX_N,
) -> Recall:
    """Recall of one query set against one database, true positives from the eval thresholds."""
    for name, desc, xy in (("query", query_descriptors, query_xy), ("database", database_descriptors, database_xy)):
        if len(desc) != len(xy):
            raise VxpError(f"{len(desc)} {name} descriptors for {len(xy)} {name} positions")
    truth = positives(query_xy, query_yaw, database_xy, database_yaw, thresholds, query_time_s, database_time_s)
    return retrieval_recall(query_descriptors, database_descriptors, truth, max_n)


# --------------------------------------------------------------------------------------------- run pairs


QUERY_SETS = ("test-regions", "all")


@dataclass(frozen=True)
class RunSamples:
    """One run's samples as evaluation needs them, in the row order of that run's descriptor arrays."""

    positions: np.ndarray  # N x 2 (northing, easting)
    yaws: np.ndarray
    times_s: np.ndarray
    is_query: np.ndarray  # bool: may be a query (inside a test region)
    condition: str  # the run's condition label, e.g. "night"

    @classmethod
    def from_dataset(cls, dataset: PlaceDataset, run: str, queries: str = "test-regions") -> RunSamples:
        """queries: "test-regions" (the samples inside the test regions may be queries) or "all" (every sample:
        a town held out of training, whole)."""
        if queries not in QUERY_SETS:
            raise VxpError(f"queries must be one of {', '.join(QUERY_SETS)}, got {queries!r}")
        idx = dataset.run_indices(run)
        xy = dataset.positions(idx)
        labels = sorted({dataset.samples[i].condition for i in idx} - {""})
        return cls(
            positions=xy,
            yaws=dataset.yaws(idx),
            times_s=dataset.timestamps_s(idx),
            is_query=np.ones(len(idx), bool) if queries == "all" else in_test_regions(xy, dataset.header.test_regions),
            condition="+".join(labels) or "unlabelled",
        )


@dataclass
class PairRecall:
    query_run: str
    database_run: str
    query_condition: str
    database_condition: str
    recall: Recall


@dataclass
class MeanRecall:
    """Unweighted mean over the run pairs that had at least one evaluated query."""

    recall_at: np.ndarray
    recall_at_1_percent: float
    num_pairs: int  # pairs in the mean
    num_evaluated: int  # queries evaluated, summed over those pairs
    num_skipped: int  # queries skipped (no true positive), summed over those pairs


@dataclass
class Evaluation:
    mean: MeanRecall
    by_condition: dict[tuple[str, str], MeanRecall]  # (query condition, database condition) -> mean
    pairs: list[PairRecall] = field(default_factory=list)
    pairs_without_queries: list[tuple[str, str]] = field(default_factory=list)


def _mean(pairs: list[PairRecall], max_n: int) -> MeanRecall:
    used = [p.recall for p in pairs if p.recall.num_evaluated]
    if not used:
        return MeanRecall(np.full(max_n, np.nan), float("nan"), 0, 0, sum(p.recall.num_skipped for p in pairs))
    return MeanRecall(
        recall_at=np.mean([r.recall_at for r in used], axis=0),
        recall_at_1_percent=float(np.mean([r.recall_at_1_percent for r in used])),
        num_pairs=len(used),
        num_evaluated=sum(r.num_evaluated for r in used),
        num_skipped=sum(r.num_skipped for r in used),
    )


def evaluate_run_pairs(
    query_descriptors: Mapping[str, np.ndarray],
    database_descriptors: Mapping[str, np.ndarray],
    runs: Mapping[str, RunSamples],
    thresholds: Thresholds,
    max_n: int = MAX_N,
    progress: bool = True,
    pairs: Sequence[tuple[str, str]] = (),
) -> Evaluation:
    """Evaluate every ordered (query run, database run) pair of different runs (or only `pairs`, when given, as
    a dataset header's eval_pairs prescribe, e.g. ViViD++ day1 -> day2 and night -> day2) and average.

    query_descriptors / database_descriptors: per run, one row per sample of `runs[run]` (the two modalities
    of a cross-modal mode, or the same arrays for 2D-2D / 3D-3D). Queries are a run's samples with `is_query`
    (the test regions), the database is the whole other run. Revisit protocols (KITTI: queries and database
    sampled from one sequence) store the two samplings as separate runs on the same clock, so the time-gap rule
    applies across them; pairs of unrelated sequences then have no positives and drop out of the mean.
    """
    for side, table in (("query", query_descriptors), ("database", database_descriptors)):
        for run, desc in table.items():
            if run not in runs:
                raise VxpError(f"{side} descriptors given for unknown run {run!r}")
            if len(desc) != len(runs[run].positions):
                raise VxpError(f"run {run!r}: {len(desc)} {side} descriptors for {len(runs[run].positions)} samples")
    wanted = {tuple(p) for p in pairs}
    pairs = [(q, d) for q in query_descriptors for d in database_descriptors
             if q != d and (not wanted or (q, d) in wanted)]
    if not pairs:
        raise VxpError("evaluation needs at least two runs (one query run and a different database run)")
    results = []
    for q, d in tqdm(pairs, desc="run pairs", unit="pair", disable=not progress):
        qs, ds = runs[q], runs[d]
        rows = np.flatnonzero(qs.is_query)
        recall = evaluate_retrieval(
            np.asarray(query_descriptors[q])[rows],
            qs.positions[rows],
            qs.yaws[rows],
            database_descriptors[d],
            ds.positions,
            ds.yaws,
            thresholds,
            qs.times_s[rows],
            ds.times_s,
            max_n,
        )
        recall.query_rows = rows[recall.query_rows]  # rows of the whole query run, for plots on its trajectory
        results.append(PairRecall(q, d, qs.condition, ds.condition, recall))
    mean = _mean(results, max_n)
    if mean.num_pairs == 0:
        raise VxpError(
            f"no query of any of the {len(pairs)} run pairs has a true positive in its database: check the test "
            "regions and the eval thresholds"
        )
    groups: dict[tuple[str, str], list[PairRecall]] = {}
    for p in results:
        groups.setdefault((p.query_condition, p.database_condition), []).append(p)
    return Evaluation(
        mean=mean,
        by_condition={key: _mean(group, max_n) for key, group in sorted(groups.items())},
        pairs=results,
        pairs_without_queries=[(p.query_run, p.database_run) for p in results if not p.recall.num_evaluated],
    )


# --------------------------------------------------------------------------------------------- writers


def _number(x: float) -> float | None:
    return None if math.isnan(x) else round(float(x), 4)


def _mean_dict(m: MeanRecall) -> dict[str, Any]:
    return {
        "recall_at": [_number(v) for v in m.recall_at],
        "recall_at_1_percent": _number(m.recall_at_1_percent),
        "num_pairs": m.num_pairs,
        "num_evaluated": m.num_evaluated,
        "num_skipped": m.num_skipped,
    }


def evaluation_dict(evaluation: Evaluation) -> dict[str, Any]:
    """JSON-ready summary of one mode (recalls in percent, null where undefined)."""
    return {
        "mean": _mean_dict(evaluation.mean),
        "by_condition": [
            {"query_condition": q, "database_condition": d, **_mean_dict(m)}
            for (q, d), m in evaluation.by_condition.items()
        ],
        "pairs": [
            {
                "query_run": p.query_run,
                "database_run": p.database_run,
                "recall_at": [_number(v) for v in p.recall.recall_at],
                "recall_at_1_percent": _number(p.recall.recall_at_1_percent),
                "one_percent_k": p.recall.one_percent_k,
                "num_evaluated": p.recall.num_evaluated,
                "num_skipped": p.recall.num_skipped,
            }
            for p in evaluation.pairs
        ],
        "pairs_without_queries": [list(p) for p in evaluation.pairs_without_queries],
    }


def write_results_json(
    results: Mapping[str, Evaluation], path: Path | str, meta: Mapping[str, Any] | None = None
) -> None:
    """One JSON file for all modes ("2D-3D", ...), with the protocol's conventions spelled out."""
    doc = {
        "protocol": {
            "recall_unit": "percent",
            "recall_at": "index n - 1 holds Recall@n",
            "one_percent_k": "max(round(N_db / 100), 1), halves up",
            "queries_without_positive": "skipped",
            "pair_average": "unweighted mean over ordered run pairs with at least one evaluated query",
            "distance": "euclidean, exact; ties to the lower database index",
        },
        "meta": dict(meta or {}),
        "modes": {mode: evaluation_dict(ev) for mode, ev in results.items()},
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")


def _pct(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x:.1f}"


def markdown_tables(results: Mapping[str, Evaluation]) -> str:
    """The mean per mode, then the per-condition-pair breakdown, as markdown tables."""
    if not results:
        raise VxpError("no evaluation results to tabulate")
    means = []
    for mode, ev in results.items():
        m, r = ev.mean, ev.mean.recall_at
        at = [_pct(r[n - 1]) if n <= len(r) else "n/a" for n in (1, 5, 10, 25)]
        means.append([mode, *at, _pct(m.recall_at_1_percent), m.num_pairs, m.num_evaluated, m.num_skipped])
    conditions = [[mode, q, d, _pct(m.recall_at[0]), _pct(m.recall_at_1_percent), m.num_pairs]
                  for mode, ev in results.items() for (q, d), m in ev.by_condition.items()]
    headers = ["Mode", "R@1", "R@5", "R@10", "R@25", "R@1%", "Pairs", "Queries evaluated", "Queries skipped"]
    lines = [*report.table(headers, means), "",
             *report.table(["Mode", "Query condition", "Database condition", "R@1", "R@1%", "Pairs"], conditions)]
    return "\n".join(lines) + "\n"


def write_results_markdown(results: Mapping[str, Evaluation], path: Path | str) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(markdown_tables(results), encoding="utf-8")
