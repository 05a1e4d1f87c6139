"""Prometheus metrics in the text exposition format (version 0.0.4): counters, gauges and histograms with labels.

Small and thread-safe; `render()` is what `GET /metrics` returns.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)

Labels = tuple[tuple[str, str], ...]


def _key(labels: dict[str, str]) -> Labels:
    return tuple(sorted(labels.items()))


def _format(labels: Labels, extra: Iterable[tuple[str, str]] = ()) -> str:
    pairs = list(labels) + list(extra)
    if not pairs:
        return ""
    escaped = (value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"') for _, value in pairs)
    return "{" + ",".join(f'{name}="{value}"' for (name, _), value in zip(pairs, escaped)) + "}"


def _number(value: float) -> str:
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    return repr(float(value))


class _Metric:
    kind = ""

    def __init__(self, name: str, help_text: str) -> None:
        self.name, self.help = name, help_text
        self._lock = threading.Lock()
        REGISTRY.append(self)

    def _header(self) -> list[str]:
        return [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} {self.kind}"]


class Counter(_Metric):
    kind = "counter"

    def __init__(self, name: str, help_text: str) -> None:
        super().__init__(name, help_text)
        self._values: dict[Labels, float] = {}

    def inc(self, amount: float = 1.0, **labels: str) -> None:
        with self._lock:
            key = _key(labels)
            self._values[key] = self._values.get(key, 0.0) + amount

    def render(self) -> list[str]:
        with self._lock:
            return self._header() + [f"{self.name}{_format(k)} {_number(v)}" for k, v in sorted(self._values.items())]


class Gauge(Counter):
    kind = "gauge"

    def set(self, value: float, **labels: str) -> None:
        with self._lock:
            self._values[_key(labels)] = float(value)

    def remove(self, **labels: str) -> None:
        with self._lock:
            self._values.pop(_key(labels), None)


class Histogram(_Metric):
    kind = "histogram"

    def __init__(self, name: str, help_text: str, buckets: tuple[float, ...] = LATENCY_BUCKETS) -> None:
        super().__init__(name, help_text)
        self.buckets = buckets
        self._series: dict[Labels, tuple[list[int], list[float]]] = {}  # bucket counts, [sum, count]

    def observe(self, value: float, **labels: str) -> None:
        with self._lock:
            counts, totals = self._series.setdefault(_key(labels), ([0] * len(self.buckets), [0.0, 0.0]))
            for i, bound in enumerate(self.buckets):
                if value <= bound:
                    counts[i] += 1
            totals[0] += value
            totals[1] += 1

    def render(self) -> list[str]:
        lines = self._header()
        with self._lock:
            for key, (counts, (total, count)) in sorted(self._series.items()):
                for bound, n in zip(self.buckets, counts):
                    lines.append(f"{self.name}_bucket{_format(key, [('le', _number(bound))])} {n}")
                lines.append(f"{self.name}_bucket{_format(key, [('le', '+Inf')])} {int(count)}")
                lines.append(f"{self.name}_sum{_format(key)} {_number(total)}")
                lines.append(f"{self.name}_count{_format(key)} {int(count)}")
        return lines


REGISTRY: list[_Metric] = []

REQUESTS = Counter("vxp_http_requests_total", "HTTP requests by method, route and status code.")
LATENCY = Histogram("vxp_http_request_duration_seconds", "HTTP request latency by method and route.")
ENCODE_SECONDS = Histogram("vxp_encode_duration_seconds", "Time to encode one image or cloud.")
BATCH_SIZE = Histogram("vxp_batch_size", "Items run together in one micro-batch (image encodes, searches).",
                       buckets=(1, 2, 4, 8, 16, 32, 64))
SEARCH_SECONDS = Histogram("vxp_search_duration_seconds", "Time of one index search (FAISS or prior-restricted).")
INDEX_SIZE = Gauge("vxp_index_places", "Places in each map's index, by map name.")
JOB_PLACES = Counter("vxp_job_places_total", "Rows processed by bulk jobs, by outcome (added, existing, failed).")


def render() -> str:
    return "\n".join(line for metric in REGISTRY for line in metric.render()) + "\n"
