"""Latency statistics and host facts, defined once: the profiler's report and the benchmarks both use these."""

from __future__ import annotations

import os
import platform
import sys
from typing import Sequence

import numpy as np

PERCENTILES = (50.0, 90.0, 95.0, 99.0, 99.9)


def _pkey(p: float) -> str:
    return "p" + (f"{p:g}".replace(".", "_") if p != int(p) else str(int(p)))


def latency_stats(samples_ms: Sequence[float]) -> dict:
    """mean, std, CoV, min/max, p50/p90/p95/p99/p99.9 (numpy 'linear' percentiles) and FPS of one stream."""
    x = np.asarray(samples_ms, dtype=np.float64)
    if x.size == 0:
        raise ValueError("no samples")
    mean = float(x.mean())
    std = float(x.std(ddof=1)) if x.size > 1 else 0.0
    out = {
        "n": int(x.size),
        "mean": mean,
        "std": std,
        "cov": std / mean if mean > 0 else 0.0,
        "min": float(x.min()),
        "max": float(x.max()),
    }
    for p in PERCENTILES:
        out[_pkey(p)] = float(np.percentile(x, p))
    out["fps"] = 1000.0 / mean if mean > 0 else float("inf")
    return out


def proc_status_kb() -> dict[str, int]:
    """VmRSS/VmHWM of this process in kB (Linux /proc); elsewhere psutil's RSS and getrusage's max RSS."""
    out: dict[str, int] = {}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                k, _, v = line.partition(":")
                if k in ("VmRSS", "VmHWM"):
                    out[k] = int(v.split()[0])
    except OSError:
        import resource

        from ..extras import require

        psutil = require("psutil", "profile")

        out["VmRSS"] = psutil.Process().memory_info().rss // 1024
        ru = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        out["VmHWM"] = ru // 1024 if sys.platform == "darwin" else ru  # bytes on macOS, kB on Linux
    return out


def host_facts() -> dict:
    """What a latency figure depends on: CPU, cores this process may use, RAM, load, Python, OS."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
    return {
        "machine": platform.machine(),
        "cpu": cpu_model(),
        "cpus_available": len(cpus),
        "ram_gb": round(_ram_bytes() / 2**30, 1),
        "loadavg_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "system": platform.platform(terse=True),
    }


def _ram_bytes() -> int:
    # sysconf answers on Linux and macOS without psutil, which the base install does not carry.
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        from ..extras import require

        return require("psutil", "profile").virtual_memory().total


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def arch_family(machine: str) -> str:
    m = machine.lower()
    return "aarch64" if m in ("aarch64", "arm64") else "x86_64" if m in ("x86_64", "amd64") else m
