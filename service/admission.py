"""Admission: what a request may take of the service's shared capacity before it runs, and what it is told if not.

One `Admission` guards one capacity: a weighted budget (bytes of memory for the decodes that run at once, each
request weighing its own estimated cost) and, optionally, a number of slots (the decode workers). A request whose
own cost exceeds the budget can never run: 413 naming the setting. A request that would overflow the budget or the
slots now waits up to `wait_seconds` for running ones to finish, then gets 503 with Retry-After. Waiting is bounded
so that a flood of costly requests queues briefly and is then turned away, instead of piling up threads; work that
must not fail for being early (a bulk job's rows, one at a time) waits for its turn instead (`patient`). Other
limits (per-client rate limits, say) join here as further conditions of `admit`.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from service.errors import Busy, TooLarge


class Admission:
    """A weighted budget of `budget` units and at most `slots` holders at once (None: no slot limit).
    `setting` names the budget's environment variable in the messages."""

    def __init__(self, budget: int, slots: int | None, wait_seconds: float, setting: str) -> None:
        self.budget, self.slots, self.wait_seconds, self.setting = budget, slots, wait_seconds, setting
        self._used = 0
        self._holders = 0
        self._changed = threading.Condition()

    @property
    def used(self) -> int:
        with self._changed:
            return self._used

    @contextmanager
    def admit(self, cost: int, what: str, patient: bool = False) -> Iterator[None]:
        """Hold `cost` units of the budget and one slot while the block runs; `what` names the work in errors.
        `patient`: wait for room however long the work ahead takes, never 503."""
        if cost > self.budget:
            raise TooLarge(f"{what} needs about {cost} bytes, more than the budget of {self.budget} bytes for"
                           f" all decodes at once ({self.setting})")
        deadline = time.monotonic() + self.wait_seconds
        with self._changed:
            while self._used + cost > self.budget or (self.slots is not None and self._holders >= self.slots):
                left = None if patient else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise Busy(f"the service is busy: {what} needs about {cost} bytes and {self._used} of the"
                               f" {self.budget} bytes ({self.setting}) are in use; retry shortly",
                               retry_after=max(1, math.ceil(self.wait_seconds)))
                self._changed.wait(left)
            self._used += cost
            self._holders += 1
        try:
            yield
        finally:
            with self._changed:
                self._used -= cost
                self._holders -= 1
                self._changed.notify_all()
