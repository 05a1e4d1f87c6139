"""Micro-batching (service/batching.py): concurrent items run together, each caller gets its own result, a lone item
does not wait, errors reach every caller; batched image encodes and searches equal one-at-a-time ones."""

from __future__ import annotations

import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import ClassVar

import numpy as np
import pytest

from service import batching
from service.batching import MicroBatcher
from service.encoders import Encoders
from service.errors import ConfigError
from service.settings import Settings
from tests.service.conftest import IMAGE_SIZE


class Recorder:
    """A batch function that doubles its items, records each batch and can be held back by an event (`started`:
    a batch has begun)."""

    def __init__(self) -> None:
        self.batches: list[list[int]] = []
        self.started = threading.Event()
        self.release = threading.Event()
        self.release.set()

    def __call__(self, items: list[int]) -> list[int]:
        self.started.set()
        self.release.wait(60)
        self.batches.append(list(items))
        return [2 * i for i in items]


def test_items_waiting_behind_a_running_batch_form_the_next_one() -> None:
    run = Recorder()
    batcher = MicroBatcher(run, max_batch=4, window_s=0.0, name="test")
    try:
        run.release.clear()  # the first batch blocks, so the other submissions queue up behind it
        with ThreadPoolExecutor(9) as pool:
            first = pool.submit(batcher.submit, 0)
            assert run.started.wait(60)  # the worker holds item 0 alone
            rest = [pool.submit(batcher.submit, i) for i in range(1, 9)]
            deadline = time.monotonic() + 60
            while batcher._queue.qsize() < 8:  # all eight queued behind it
                assert time.monotonic() < deadline
                time.sleep(0.01)
            run.release.set()
            results = [first.result(60)] + [f.result(60) for f in rest]
        assert results == [2 * i for i in range(9)]  # each caller its own result
        assert run.batches[0] == [0] and [len(b) for b in run.batches[1:]] == [4, 4]  # at most max_batch
        assert sorted(i for b in run.batches for i in b) == list(range(9))
    finally:
        batcher.close()


class WaitsRecorded(queue.SimpleQueue):
    """The batcher's queue, recording every timeout the worker waits on for more items."""

    timeouts: ClassVar[list[float]] = []

    def get(self, block: bool = True, timeout: float | None = None):
        if timeout is not None:
            self.timeouts.append(timeout)
        return super().get(block, timeout)


def test_a_lone_item_does_not_wait_and_a_window_collects_more(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without a window the worker takes only what is already queued (it never waits for more); with one it
    waits, up to the window, for the batch to fill: here the window is long and the batch fills first."""
    monkeypatch.setattr(batching.queue, "SimpleQueue", WaitsRecorded)
    monkeypatch.setattr(WaitsRecorded, "timeouts", [])
    run = Recorder()
    batcher = MicroBatcher(run, max_batch=8, window_s=0.0, name="test")
    assert batcher.submit(3) == 6
    batcher.close()
    assert WaitsRecorded.timeouts == [] and run.batches == [[3]]
    windowed = MicroBatcher(run, max_batch=3, window_s=600.0, name="test")
    try:
        with ThreadPoolExecutor(3) as pool:
            futures = [pool.submit(windowed.submit, i) for i in range(3)]
            assert [f.result(60) for f in futures] == [0, 2, 4]
        assert sorted(run.batches[-1]) == [0, 1, 2]  # one batch, closed by its size, not by the window
        assert len(WaitsRecorded.timeouts) == 2 and all(0 < t <= 600.0 for t in WaitsRecorded.timeouts)
    finally:
        windowed.close()


def test_a_failing_batch_fails_each_caller_and_the_worker_goes_on() -> None:
    calls = []

    def run(items: list[int]) -> list[int]:
        calls.append(items)
        if any(i < 0 for i in items):
            raise ValueError("negative")
        return items

    batcher = MicroBatcher(run, max_batch=4, window_s=0.0, name="test")
    try:
        with pytest.raises(ValueError, match="negative"):
            batcher.submit(-1)
        assert batcher.submit(5) == 5
    finally:
        batcher.close()
    assert batcher.submit(7) == 7  # closed: runs in the caller's thread
    assert MicroBatcher(run, max_batch=1, window_s=0.0, name="test")._thread is None  # 1: no worker at all
    with pytest.raises(ValueError, match="max_batch must be at least 1"):
        MicroBatcher(run, max_batch=0, window_s=0.0, name="test")


def test_batched_image_encodes_equal_single_ones(artifacts) -> None:
    width, height = IMAGE_SIZE
    images = [np.random.default_rng(i).integers(0, 256, (height, width, 3), np.uint8) for i in range(12)]
    single = Encoders(artifacts, threads=1)
    batched = Encoders(artifacts, threads=1, image_batch=4, batch_window_s=0.01)
    try:
        expected = [single.encode_image(image)[0] for image in images]
        with ThreadPoolExecutor(12) as pool:
            got = list(pool.map(lambda image: batched.encode_image(image)[0], images))
        for e, g in zip(expected, got):
            np.testing.assert_allclose(g, e, rtol=1e-5, atol=1e-6)
    finally:
        single.close()
        batched.close()


def test_batched_searches_equal_single_ones(make_client) -> None:
    from tests.service.conftest import admin, npy_bytes

    client = make_client(search_batch="8", batch_window_ms="5")
    assert client.post("/v1/maps", json={"name": "m", "modality": "cloud"}, headers=admin()).status_code == 201
    for i in range(6):
        assert client.post("/v1/maps/m/places", files={"file": (f"{i}.npy", npy_bytes(i))},
                           data={"northing": float(i), "easting": 0.0}, headers=admin()).status_code == 201
    queries = [(np.random.default_rng(100 + i).standard_normal(16).tolist(), 1 + i % 5) for i in range(10)]

    def ask(query: tuple[list[float], int]) -> list[tuple[int, float]]:
        response = client.post("/v1/maps/m/query/descriptor", json={"descriptor": query[0], "k": query[1]})
        assert response.status_code == 200, response.text
        return [(hit["place"]["id"], hit["distance"]) for hit in response.json()["results"]]

    alone = [ask(q) for q in queries]
    with ThreadPoolExecutor(10) as pool:
        together = list(pool.map(ask, queries))
    assert together == alone and [len(a) for a in alone] == [q[1] for q in queries]


def test_batch_settings_are_checked() -> None:
    env = {"VXP_ARTIFACTS": "a", "VXP_STORE": "s"}
    settings = Settings.from_env({**env, "VXP_IMAGE_BATCH": "1", "VXP_BATCH_WINDOW_MS": "0"})
    assert (settings.image_batch, settings.batch_window_ms) == (1, 0.0)
    with pytest.raises(ConfigError, match="VXP_BATCH_WINDOW_MS='-1' must be non-negative"):
        Settings.from_env({**env, "VXP_BATCH_WINDOW_MS": "-1"})
    with pytest.raises(ConfigError, match="VXP_IMAGE_BATCH='0' must be positive"):
        Settings.from_env({**env, "VXP_IMAGE_BATCH": "0"})
