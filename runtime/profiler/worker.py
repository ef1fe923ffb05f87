"""The measuring process: ``python -m edgebc.runtime.profiler.worker SPEC.json``.

It imports only the runtime, loads the bundle, warms up and times ``Policy.act`` frame by frame
(the stage split comes from ``Policy.last_stages_ns``, which ``act`` records), then writes its raw
result next to the spec. Run in a fresh process, so its peak RSS (VmHWM) is the policy's alone;
``edge-profile --on`` runs this same module on another machine.
"""

from __future__ import annotations

import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from .stats import host_facts, proc_status_kb

#: The policy process must stay torch-free and must not drag in the training or simulator stages.
HEAVY_MODULES = ("torch", "edgebc.bc", "edgebc.simharness", "matplotlib", "cv2", "scipy", "treelite", "tl2cgen")


def run(spec: dict) -> dict:
    """Measure as ``spec`` says; returns the raw result (raises EdgeBCError/OSError/ValueError on bad input)."""
    result: dict = {"pid": os.getpid(), "python": sys.executable, "host": host_facts()}
    if spec.get("cpus"):
        os.sched_setaffinity(0, spec["cpus"])
    result["cpus"] = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    mem = {"start": proc_status_kb()}
    t = time.perf_counter()
    import onnxruntime

    from ..policy import load
    from ..providers import ExecutionConfig, ProviderFallbackWarning

    result["import_ms"] = (time.perf_counter() - t) * 1e3
    result["onnxruntime"] = onnxruntime.__version__
    mem["after_import"] = proc_status_kb()
    images = np.load(spec["frames"])
    t = time.perf_counter()
    execution = ExecutionConfig(**spec["execution"]) if spec.get("execution") else None
    trust = {"trusted_keys": spec["trusted_keys"], "allow_native": spec["allow_native"]}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ProviderFallbackWarning)
        policy = load(spec["bundle"], threads=spec["threads"], providers=execution, **trust)
    # A fallback warning would be lost on this process's stderr: it goes into the result and the report.
    result["provider_warnings"] = [str(w.message) for w in caught if issubclass(w.category, ProviderFallbackWarning)]
    result["load_ms"] = (time.perf_counter() - t) * 1e3
    result["execution"] = policy.execution
    result["provenance"] = policy.provenance()
    mem["after_load"] = proc_status_kb()
    resize = images.shape[1:3] != policy.spec.shape
    t = time.perf_counter()
    policy.act(images[0], resize=resize)
    result["first_inference_ms"] = (time.perf_counter() - t) * 1e3
    for k in range(spec["warmup"]):
        policy.act(images[k % len(images)], resize=resize)

    n_min, min_s, n_max = spec["frames_min"], spec["min_seconds"], spec["max_frames"]
    pre, inf, post = [], [], []
    clock = time.perf_counter_ns
    cpu0, t_start = os.times(), clock()
    deadline = t_start + int(min_s * 1e9)
    n = 0
    while n < n_max and (n < n_min or clock() < deadline):
        policy.act(images[n % len(images)], resize=resize)
        a, b, c = policy.last_stages_ns
        pre.append(a)
        inf.append(b)
        post.append(c)
        n += 1
    wall_ns = clock() - t_start
    cpu1 = os.times()
    mem["end"] = proc_status_kb()
    cpu_s = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)
    return result | {
        "frames": n,
        "seconds": wall_ns / 1e9,
        "stopped_by": "max_frames"
        if n >= n_max and (n < n_min or wall_ns < min_s * 1e9)
        else ("min_seconds" if n > n_min else "frames"),
        "resized_input": bool(resize),
        "heavy_modules_loaded": sorted(m for m in HEAVY_MODULES if m in sys.modules),
        "cpu": {"process_cpu_s": cpu_s, "wall_s": wall_ns / 1e9, "utilisation": cpu_s / (wall_ns / 1e9)},
        "memory_kb": mem,
        "samples_ns": {"preprocess": pre, "inference": inf, "postprocess": post},
    }


def main(spec_path: str) -> int:
    """Run the spec at ``spec_path``; the result (or the error, typed) goes to the spec's ``result`` path."""
    from ..errors import EdgeBCError

    spec = json.loads(Path(spec_path).read_text())
    try:
        result, rc = run(spec), 0
    except EdgeBCError as e:
        result, rc = {"error": {"type": type(e).__name__, "message": str(e)}}, 2
    except (OSError, ValueError) as e:  # an unreadable frames file, a bad thread count
        result, rc = {"error": {"type": "ProfileError", "message": f"{type(e).__name__}: {e}"}}, 2
    Path(spec["result"]).write_text(json.dumps(result))
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
