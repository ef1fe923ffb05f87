"""edge-profile: does a bundle fit a device? Latency, memory and size measured against a device profile.

Measures the way onnxruntime_perf_test / trtexec / MLPerf single-stream do: load time, first
inference, warm-up, then N timed single frames or a minimum duration (whichever is longer), with
``Policy.act``'s own per-stage timing (preprocess / inference / postprocess). That runs in a fresh
subprocess that imports only the runtime, so its peak RSS (VmHWM) is the policy process's, not the
profiler's. The profile caps the threads (and pins the cores where the host has more); latency on
another device is only ever an *estimate*, labelled as one.

One job per module:
- ``stats``: latency statistics and host facts (shared with the benchmarks);
- ``worker``: the measuring process (``python -m edgebc.runtime.profiler.worker SPEC``);
- ``measurement``: ``measure(bundle, images, threads=...)``, one run of the worker, and the input frames;
- ``budget``: ``profile_bundle(bundle, profile, ...)``, measure + budgets + verdicts -> the report dict;
- ``report``: the table, profile.md, the histogram, ``write_report``;
- ``compare``: ``edge-profile compare A.json B.json ...``, reports side by side;
- ``cli``: ``edge-profile`` (``--on PREFIX`` measures on the device itself).
"""

from __future__ import annotations

import importlib

# Names re-exported from the sub-modules, imported on first use: the measuring worker is started as
# ``-m edgebc.runtime.profiler.worker`` and must not pay for (or be measured with) the report code.
_EXPORTS = {
    "PERCENTILES": "stats",
    "latency_stats": "stats",
    "host_facts": "stats",
    "measure": "measurement",
    "sample_frames": "measurement",
    "load_frames": "measurement",
    "MAX_UNIQUE_FRAMES": "measurement",
    "profile_bundle": "budget",
    "REPORT_FORMAT": "budget",
    "REPORT_VERSION": "budget",
    "STAGES": "budget",
    "summary_table": "report",
    "render_markdown": "report",
    "plot_histogram": "report",
    "write_report": "report",
    "main": "cli",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{mod}", __name__), name)


def __dir__():
    return __all__
