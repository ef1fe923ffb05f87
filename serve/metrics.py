"""Request counters and a latency histogram, exposed in the Prometheus text format (``GET /metrics``).

A few lines of exposition format instead of a prometheus_client dependency: the server only
needs counters and one histogram, and a registry per app keeps tests independent.
"""
from __future__ import annotations

import bisect
import threading
import time
from collections import defaultdict

#: Histogram bucket upper bounds in seconds: fine below 10 ms, where /act should live.
BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)


def _labels(**kv: str) -> str:
    esc = {k: str(v).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") for k, v in kv.items()}
    return "{" + ",".join(f'{k}="{v}"' for k, v in esc.items()) + "}"


class Metrics:
    """Thread-safe counts by (method, route, status), per-route latency histograms, error counts by code."""

    def __init__(self, info: dict[str, str] | None = None) -> None:
        self.info = dict(info or {})
        self._lock = threading.Lock()
        self._requests: dict[tuple[str, str, int], int] = defaultdict(int)
        self._errors: dict[tuple[str, str], int] = defaultdict(int)
        self._hist: dict[str, list[int]] = {}
        self._sum: dict[str, float] = defaultdict(float)
        self._inference: list[int] = [0] * (len(BUCKETS) + 1)
        self._inference_sum = 0.0
        self.started = time.time()

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        i = bisect.bisect_left(BUCKETS, seconds)
        with self._lock:
            self._requests[(method, route, status)] += 1
            h = self._hist.setdefault(route, [0] * (len(BUCKETS) + 1))
            h[i] += 1
            self._sum[route] += seconds

    def error(self, route: str, code: str) -> None:
        with self._lock:
            self._errors[(route, code)] += 1

    def observe_inference(self, seconds: float) -> None:
        i = bisect.bisect_left(BUCKETS, seconds)
        with self._lock:
            self._inference[i] += 1
            self._inference_sum += seconds

    def count(self, route: str, status: int | None = None) -> int:
        with self._lock:
            return sum(n for (_, r, s), n in self._requests.items() if r == route and status in (None, s))

    def render(self) -> str:
        """The Prometheus text exposition format, version 0.0.4."""
        with self._lock:
            requests = sorted(self._requests.items())
            errors = sorted(self._errors.items())
            hist = {r: list(h) for r, h in sorted(self._hist.items())}
            sums = dict(self._sum)
            inference, inference_sum = list(self._inference), self._inference_sum
        out = ["# HELP edgebc_http_requests_total HTTP requests by method, route and status.",
               "# TYPE edgebc_http_requests_total counter"]
        out += [
            f"edgebc_http_requests_total{_labels(method=m, route=r, status=str(s))} {n}" for (m, r, s), n in requests
        ]
        out += [
            "# HELP edgebc_http_errors_total Refused or failed requests by route and error code.",
            "# TYPE edgebc_http_errors_total counter",
        ]
        out += [f"edgebc_http_errors_total{_labels(route=r, code=c)} {n}" for (r, c), n in errors]
        out += [
            "# HELP edgebc_http_request_duration_seconds Time from request start to response end.",
            "# TYPE edgebc_http_request_duration_seconds histogram",
        ]
        for route, h in hist.items():
            out += _histogram("edgebc_http_request_duration_seconds", h, sums[route], route=route)
        out += [
            "# HELP edgebc_inference_duration_seconds Time in Policy.act (decode excluded).",
            "# TYPE edgebc_inference_duration_seconds histogram",
        ]
        out += _histogram("edgebc_inference_duration_seconds", inference, inference_sum)
        out += [
            "# HELP edgebc_model_info The bundle being served.",
            "# TYPE edgebc_model_info gauge",
            f"edgebc_model_info{_labels(**self.info)} 1",
        ]
        out += [
            "# HELP edgebc_process_start_time_seconds Start time of the server since the epoch.",
            "# TYPE edgebc_process_start_time_seconds gauge",
            f"edgebc_process_start_time_seconds {self.started:.3f}",
        ]
        return "\n".join(out) + "\n"


def _histogram(name: str, counts: list[int], total: float, **labels: str) -> list[str]:
    lines, cum = [], 0
    for le, n in zip((*(f"{b:g}" for b in BUCKETS), "+Inf"), counts):
        cum += n
        lines.append(f"{name}_bucket{_labels(**labels, le=le)} {cum}")
    tail = _labels(**labels) if labels else ""
    lines += [f"{name}_sum{tail} {total:.6f}", f"{name}_count{tail} {cum}"]
    return lines
