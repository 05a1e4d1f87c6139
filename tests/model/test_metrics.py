import json
from pathlib import Path

import numpy as np
import pytest

from model.data.format import Calibration, Header, PlaceDataset, Region, Sample, Thresholds
from model.errors import VxpError
from model.eval.recall import (
    RunSamples,
    evaluate_retrieval,
    evaluate_run_pairs,
    markdown_tables,
    one_percent_k,
    rank_database,
    retrieval_recall,
    write_results_json,
    write_results_markdown,
)

EVAL = Thresholds(positive_m=20.0)


def _line(xs):
    return np.stack([np.asarray(xs, dtype=float), np.zeros(len(xs))], axis=1)


def test_recall_hand_made_with_skipped_query():
    db_xy = _line([0, 100, 200, 300])
    db_desc = np.eye(4)
    q_xy = _line([0, 200, 1000])  # the third query has no true positive anywhere
    q_desc = np.array([[0.4, 0.6, 0, 0], [0, 0, 1, 0], [1, 0, 0, 0]])  # q0 ranks db1 before its positive db0
    r = evaluate_retrieval(q_desc, q_xy, np.zeros(3), db_desc, db_xy, np.zeros(4), EVAL)
    assert (r.num_evaluated, r.num_skipped) == (2, 1)
    assert r.recall_at[0] == pytest.approx(50.0)
    assert r.recall_at[1] == pytest.approx(100.0)
    assert len(r.recall_at) == 25 and r.recall_at[24] == pytest.approx(100.0)  # N > N_db: everything retrieved
    assert r.one_percent_k == 1 and r.recall_at_1_percent == pytest.approx(50.0)
    assert r.query_rows.tolist() == [0, 1] and r.top1.tolist() == [1, 2] and r.hit_at_1.tolist() == [False, True]


def test_ties_go_to_the_lower_database_index():
    q = np.zeros((1, 2))
    db = np.array([[1.0, 0.0], [0.0, 1.0]])  # both at distance 1
    assert rank_database(q, db, 2).tolist() == [[0, 1]]
    positive_second = retrieval_recall(q, db, [np.array([1])])
    positive_first = retrieval_recall(q, db, [np.array([0])])
    assert positive_second.recall_at[0] == 0.0 and positive_second.recall_at[1] == 100.0
    assert positive_first.recall_at[0] == 100.0
    # many ties at three distance levels: within each level the database order is kept
    levels = np.random.default_rng(0).integers(0, 3, 200).astype(float)
    ranking = rank_database(np.zeros((1, 1)), levels[:, None], 200)[0]
    expected = np.concatenate([np.flatnonzero(levels == v) for v in (0.0, 1.0, 2.0)])
    assert ranking.tolist() == expected.tolist()


def test_ranking_matches_brute_force_across_chunks():
    rng = np.random.default_rng(0)
    q, db = rng.normal(size=(600, 8)), rng.normal(size=(50, 8))
    exact = np.linalg.norm(q[:, None] - db[None], axis=2)
    assert np.array_equal(rank_database(q, db, 5), np.argsort(exact, axis=1, kind="stable")[:, :5])


@pytest.mark.parametrize(
    "n_db,k", [(0, 1), (49, 1), (50, 1), (149, 1), (150, 2), (249, 2), (250, 3), (251, 3), (1000, 10)]
)
def test_one_percent_k(n_db, k):
    assert one_percent_k(n_db) == k


def test_recall_at_one_percent_with_250_entries_uses_k_3():
    db_xy = _line(np.arange(250) * 100.0)
    db_desc = np.arange(250, dtype=float)[:, None]  # query descriptor 0 ranks db 0, 1, 2, 3, ...
    q_desc = np.zeros((2, 1))
    q_xy = _line([200.0, 300.0])  # positives: db 2 (rank 3, inside K = 3) and db 3 (rank 4, outside)
    r = evaluate_retrieval(q_desc, q_xy, np.zeros(2), db_desc, db_xy, np.zeros(250), EVAL)
    assert r.one_percent_k == 3
    assert r.recall_at_1_percent == pytest.approx(50.0)
    assert r.recall_at[1] == 0.0 and r.recall_at[2] == 50.0 and r.recall_at[3] == 100.0


def test_recall_at_one_percent_small_database_is_top_1():
    db_xy = _line([0, 100, 200])
    # db 1 (descriptor distance 0, but 100 m off) ranks before the true positive db 0 (distance 0.1)
    db_desc = np.array([[0.9], [1.0], [5.0]])
    r = evaluate_retrieval(np.array([[1.0]]), _line([0]), np.zeros(1), db_desc, db_xy, np.zeros(3), EVAL)
    assert r.one_percent_k == 1
    assert r.recall_at_1_percent == 0.0 and r.recall_at[0] == 0.0 and r.recall_at[1] == 100.0


def test_yaw_limit_excludes_opposite_heading():
    db_xy = _line([0, 5])
    db_yaw = np.array([np.pi, 0.1])  # db 0: same spot, facing the other way
    db_desc = np.array([[0.0], [1.0]])
    q = {"query_descriptors": np.array([[0.0]]), "query_xy": _line([0]), "query_yaw": np.zeros(1)}
    db = {"database_descriptors": db_desc, "database_xy": db_xy, "database_yaw": db_yaw}
    no_yaw = evaluate_retrieval(**q, **db, thresholds=EVAL)
    with_yaw = evaluate_retrieval(**q, **db, thresholds=Thresholds(20.0, yaw_rad=0.5))
    assert no_yaw.recall_at[0] == 100.0
    assert with_yaw.recall_at[0] == 0.0 and with_yaw.recall_at[1] == 100.0


def test_min_time_gap_revisit_rule():
    # KITTI: database = the same sequence; a positive must be at least 10 s older than the query.
    db_xy = _line([0, 0, 0, 0])
    db_t = np.array([95.0, 80.0, 200.0, 90.0])  # 5 s older, 20 s older, in the future, exactly 10 s older
    db_desc = np.array([[0.0], [3.0], [1.0], [2.0]])
    args = {
        "query_descriptors": np.array([[0.0]]),
        "query_xy": _line([0]),
        "query_yaw": np.zeros(1),
        "database_descriptors": db_desc,
        "database_xy": db_xy,
        "database_yaw": np.zeros(4),
        "thresholds": Thresholds(20.0, min_time_gap_s=10.0),
        "query_time_s": np.array([100.0]),
        "database_time_s": db_t,
    }
    r = evaluate_retrieval(**args)
    # ranking: db 0 (not: 5 s), db 2 (not: future), db 3 (yes: 10 s), db 1 (yes)
    assert r.recall_at[:3].tolist() == [0.0, 0.0, 100.0]
    args["query_time_s"] = np.array([85.0])  # now only db 1 is older, by 5 s: no positive, skipped
    assert evaluate_retrieval(**args).num_skipped == 1


def _runs(region_x=(150.0, 350.0)):
    xy = _line([0, 100, 200, 300])
    inside = (xy[:, 0] >= region_x[0]) & (xy[:, 0] <= region_x[1])
    t = np.arange(4.0)
    conditions = {"a": "day", "b": "day", "c": "night"}
    runs = {name: RunSamples(xy, np.zeros(4), t, inside, cond) for name, cond in conditions.items()}
    far = xy + np.array([10_000.0, 0.0])
    runs["d"] = RunSamples(far, np.zeros(4), t, np.zeros(4, bool), "day")
    good = (xy[:, :1] / 100.0).copy()
    desc = {"a": good, "b": good, "c": 3.0 - good, "d": good}  # night descriptors reversed: always wrong
    return runs, desc


def test_run_pairs_average_and_condition_breakdown():
    runs, desc = _runs()
    ev = evaluate_run_pairs(desc, desc, runs, EVAL, progress=False)
    assert len(ev.pairs) == 12  # ordered pairs of four different runs
    # pairs with d: d has no queries; queries of a/b/c have no positive in d -> left out of the mean
    assert sorted(ev.pairs_without_queries) == sorted([(x, "d") for x in "abc"] + [("d", x) for x in "abc"])
    assert ev.mean.num_pairs == 6
    # a->b, b->a hit everything; every pair involving the night run misses: mean (100 + 100 + 0 * 4) / 6
    assert ev.mean.recall_at[0] == pytest.approx(100 / 3)
    assert ev.mean.num_evaluated == 12 and ev.mean.num_skipped == 0
    assert ev.by_condition[("day", "day")].recall_at[0] == pytest.approx(100.0)
    assert ev.by_condition[("day", "day")].num_pairs == 2
    assert ev.by_condition[("day", "night")].recall_at[0] == 0.0
    assert ev.by_condition[("night", "day")].recall_at[0] == 0.0
    pair = next(p for p in ev.pairs if (p.query_run, p.database_run) == ("a", "b"))
    assert pair.recall.query_rows.tolist() == [2, 3]  # rows of the whole query run


def test_run_pairs_cross_modal_and_errors():
    runs, desc = _runs()
    runs = {k: runs[k] for k in "ab"}
    images = {"a": desc["a"], "b": desc["b"]}
    clouds = {"a": desc["a"] + 0.01, "b": desc["b"] + 0.01}
    ev = evaluate_run_pairs(images, clouds, runs, EVAL, progress=False)
    assert [(p.query_run, p.database_run) for p in ev.pairs] == [("a", "b"), ("b", "a")]
    assert ev.mean.recall_at[0] == 100.0
    with pytest.raises(VxpError, match="at least two runs"):
        evaluate_run_pairs({"a": desc["a"]}, {"a": desc["a"]}, runs, EVAL)
    with pytest.raises(VxpError, match="3 query descriptors for 4 samples"):
        evaluate_run_pairs({"a": desc["a"][:3], "b": desc["b"]}, clouds, runs, EVAL)
    with pytest.raises(VxpError, match="same D"):
        evaluate_run_pairs(images, {k: np.hstack([v, v]) for k, v in clouds.items()}, runs, EVAL, progress=False)
    with pytest.raises(VxpError, match="no query of any"):
        impossible = Thresholds(positive_m=20.0, min_time_gap_s=1e9)
        evaluate_run_pairs(images, clouds, runs, impossible, progress=False)


def test_run_samples_from_dataset():
    cal = Calibration(8, 8, 0.5, 0.5, 0.5, 0.5, tuple(tuple(float(i == j) for j in range(4)) for i in range(4)))
    header = Header("t", cal, Thresholds(10.0, 25.0), EVAL, (Region("r", 150.0, 350.0, -1.0, 1.0),), ("n1", "d1"))
    p = Path("/nonexistent.png")
    samples = [Sample("n1", i, 100.0 * i, 0.0, 0.0, 0.0, p, p, "night") for i in range(4)]
    samples += [Sample("d1", i * 1_000_000, 100.0 * i, 0.0, 0.0, 0.5, p, p) for i in range(3)]
    ds = PlaceDataset(Path("/x"), header, samples)
    night, unlabelled = RunSamples.from_dataset(ds, "n1"), RunSamples.from_dataset(ds, "d1")
    assert night.condition == "night" and unlabelled.condition == "unlabelled"
    assert night.is_query.tolist() == [False, False, True, True]
    assert unlabelled.times_s.tolist() == [0.0, 1.0, 2.0] and unlabelled.yaws.tolist() == [0.5] * 3


def test_writers(tmp_path):
    runs, desc = _runs()
    ev = evaluate_run_pairs(desc, desc, runs, EVAL, progress=False)
    write_results_json({"2D-2D": ev}, tmp_path / "out" / "results.json", meta={"seed": 0})
    doc = json.loads((tmp_path / "out" / "results.json").read_text())
    mode = doc["modes"]["2D-2D"]
    assert mode["mean"]["recall_at"][0] == pytest.approx(33.3333, abs=1e-3)
    assert doc["meta"] == {"seed": 0} and doc["protocol"]["queries_without_positive"] == "skipped"
    no_query = next(p for p in mode["pairs"] if p["query_run"] == "d")
    assert no_query["recall_at"][0] is None  # nan is written as null, keeping the JSON standard
    write_results_markdown({"2D-2D": ev}, tmp_path / "results.md")
    text = (tmp_path / "results.md").read_text()
    assert "| 2D-2D | 33.3 |" in text
    assert "| 2D-2D | night | day | 0.0 | 0.0 | 2 |" in text
    with pytest.raises(VxpError, match="no evaluation results"):
        markdown_tables({})


def test_run_pairs_restricted_to_the_header_eval_pairs():
    runs, desc = _runs()
    ev = evaluate_run_pairs(desc, desc, runs, EVAL, progress=False, pairs=(("a", "b"), ("c", "b")))
    assert [(p.query_run, p.database_run) for p in ev.pairs] == [("a", "b"), ("c", "b")]
    assert ev.mean.recall_at[0] == pytest.approx(50.0)  # a->b hits everything, the reversed night run c misses
