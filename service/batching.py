"""Micro-batching: concurrent requests' work run together in one call (one ONNX run for several images, one FAISS
search for several descriptors), which costs less per item than one call each.

A worker thread takes the first waiting item, then collects more for up to `window_s` (0: only those already
waiting, so a lone request never waits) and at most `max_batch` in all, runs the batch function once and hands each
caller its own result. Under load the items that arrive while a batch runs form the next one. `max_batch` 1 runs
each item in its caller's thread, as without batching, and so does a closed batcher (its worker has stopped).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from typing import Generic, TypeVar

Item = TypeVar("Item")
Result = TypeVar("Result")


class MicroBatcher(Generic[Item, Result]):
    def __init__(self, run: Callable[[list[Item]], Sequence[Result]], max_batch: int, window_s: float,
                 name: str, on_batch: Callable[[int], None] | None = None) -> None:
        if max_batch < 1 or window_s < 0:
            raise ValueError(f"max_batch must be at least 1 and window_s not negative, got {max_batch}, {window_s}")
        self.run, self.max_batch, self.window_s, self.on_batch = run, max_batch, window_s, on_batch
        self._queue: queue.SimpleQueue[tuple[Item, Future] | None] = queue.SimpleQueue()
        self._lock = threading.Lock()  # no item is queued after the worker's stop signal
        self._closed = False
        self._thread: threading.Thread | None = None
        if max_batch > 1:
            self._thread = threading.Thread(target=self._work, name=name, daemon=True)
            self._thread.start()

    def submit(self, item: Item) -> Result:
        """The result of `item`, computed in a batch (the batch function's exception if it raised)."""
        future: Future | None = None
        with self._lock:
            if self._thread is not None and not self._closed:
                future = Future()
                self._queue.put((item, future))
        return self._batch([item])[0] if future is None else future.result()

    def close(self) -> None:
        """Stop the worker once it has run every item already queued."""
        with self._lock:
            if self._thread is None or self._closed:
                return
            self._closed = True
            self._queue.put(None)
        self._thread.join(timeout=30)

    def _batch(self, items: list[Item]) -> Sequence[Result]:
        if self.on_batch is not None:
            self.on_batch(len(items))
        results = self.run(items)
        if len(results) != len(items):
            raise RuntimeError(f"a batch of {len(items)} items gave {len(results)} results")
        return results

    def _work(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch = [first]
            deadline = time.monotonic() + self.window_s
            stop = False
            while len(batch) < self.max_batch:
                wait = deadline - time.monotonic()
                try:
                    entry = self._queue.get(timeout=wait) if wait > 0 else self._queue.get_nowait()
                except queue.Empty:
                    break
                if entry is None:
                    stop = True
                    break
                batch.append(entry)
            items, futures = [item for item, _ in batch], [future for _, future in batch]
            try:
                results = self._batch(items)
            except BaseException as err:  # noqa: BLE001 - every caller of the batch gets the error; the worker goes on
                for future in futures:
                    future.set_exception(err)
            else:
                for future, result in zip(futures, results):
                    future.set_result(result)
            if stop:
                return
