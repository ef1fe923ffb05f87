"""Closed-loop benchmark: the expert, the edgecnn int8 policy, and the same policy with 45 ms (the reference
paper's CPU figure) and 100 ms of injected latency on held-out routes; plus harness speed with a policy in the loop.

    python -m bench.bench_closed_loop [--quick] [--bundle BUNDLE] [--routes 50] [--workers 2]

Without ``--bundle`` it builds one the way a user would: edge-collect (town seeds 0..), the edgebc.bc
trainer (edgecnn + MLP), edgebc.export.export_bundle (int8, calibrated on the collected frames).
Targets: expert >= 99 % success; edgecnn int8 >= 95 % success with zero collisions; >= 50x real time per worker.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import write_result

PAPER_CPU_LATENCY_MS = 45.0  # ResNet50+MLP per frame on a CPU, reference paper
# One whole control period at 10 Hz; about ResNet50+MLP on a Raspberry Pi 5 by that profile's rough speed
# estimate (~35 ms p50 on this host, bench_side_by_side, / relative_speed 0.4 = ~87 ms).
SLOW_DEVICE_LATENCY_MS = 100.0


def build_bundle(work: Path, quick: bool) -> Path:
    """edge-collect -> train edgecnn -> export int8, in ``work``; returns the bundle folder."""
    data = work / "data"
    # DART-style steering noise so the data shows how to recover from drift (closed loop needs it).
    frames, towns = ("3000", "0-3") if quick else ("20000", "0-19")
    subprocess.run([sys.executable, "-m", "edgebc.simharness.collect", "--out", str(data), "--frames", frames,
                    "--town-seed", towns, "--dart-prob", "0.1"], check=True)
    from edgebc.bc.train import TrainConfig, train
    from edgebc.export import export_bundle

    run = train(TrainConfig(backbone="edgecnn", head="mlp", epochs=4 if quick else 12, threads=2), data, work / "train",
                verbose=True)
    bundle = work / "bundle-int8"
    export_bundle(run.checkpoint, bundle, int8=True, calib=data, min_agreement=0.9)
    return bundle


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: few routes, a briefly trained policy")
    ap.add_argument("--bundle", help="an exported bundle to judge (default: build an edgecnn int8 one)")
    ap.add_argument("--routes", type=int, default=None, help="held-out routes (default 50, quick 3)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--work", help="keep the built dataset, run and bundle in this folder (default: a temp folder)")
    a = ap.parse_args(argv)
    routes = a.routes or (3 if a.quick else 50)

    from edgebc.runtime import load
    from edgebc.simharness.judge.evaluate import RunConfig, median_latency_ms, run_suite
    from edgebc.simharness.judge.suite import default_suite

    suite = default_suite(routes)  # town seeds 1000+: never used by edge-collect's defaults
    with tempfile.TemporaryDirectory(prefix="bench-closed-loop-") as tmp:
        t0 = time.perf_counter()
        work = Path(a.work or tmp)
        work.mkdir(parents=True, exist_ok=True)
        bundle = Path(a.bundle) if a.bundle else build_bundle(work, a.quick)
        build_s = time.perf_counter() - t0
        policy = load(bundle, threads=1)
        median = median_latency_ms(policy)

        def policy_run(latency_ms: float, source: str) -> RunConfig:
            return RunConfig(bundle=str(bundle), latency_ms=latency_ms, latency_source=source, plots=False)

        runs = {
            "expert": RunConfig(expert=True, plots=False, latency_source="none"),
            "policy": policy_run(median, "median measured at startup"),
            "policy_45ms": policy_run(PAPER_CPU_LATENCY_MS, "fixed (paper CPU)"),
            "policy_100ms": policy_run(SLOW_DEVICE_LATENCY_MS, "fixed (a ResNet50-class model on a Pi-class CPU)"),
        }
        out = {}
        for name, cfg in runs.items():
            res = run_suite(suite, cfg, workers=a.workers)
            agg, tim = res["aggregate"], res["timing"]
            out[name] = {"latency_ms": cfg.latency_ms, "aggregate": agg,
                         "timing": {k: v for k, v in tim.items() if k != "per_episode"}}
            print(f"{name:12s} success {agg['success_rate_pct']:6.1f} %  DS {agg['driving_score_mean']:6.1f}  "
                  f"collisions {agg['collisions']}  red {agg['red_lights']}  stop {agg['stop_signs']}  "
                  f"{tim['steps_per_s_per_worker']} steps/s/worker ({tim['realtime_factor_per_worker']}x real time)",
                  flush=True)
    pol = out["policy"]
    targets = {
        "expert_success_ge_99": out["expert"]["aggregate"]["success_rate_pct"] >= 99.0,
        "policy_success_ge_95": pol["aggregate"]["success_rate_pct"] >= 95.0,
        "policy_zero_collisions": pol["aggregate"]["collisions"] == 0,
        "realtime_ge_50x_per_worker": (pol["timing"]["realtime_factor_per_worker"] or 0) >= 50.0,
    }
    write_result("closed_loop", {
        "quick": a.quick, "routes": routes, "workers": a.workers, "suite": suite.name,
        "bundle": str(a.bundle) if a.bundle else "built: edge-collect -> edgecnn+mlp -> int8",
        "bundle_build_s": round(build_s, 1), "median_latency_ms": median,
        "runs": out, "targets": targets,
        "note": "success = goal reached without a collision; latency_ms is the fixed in-loop delay per action",
    })
    return 0


if __name__ == "__main__":
    sys.exit(main())
