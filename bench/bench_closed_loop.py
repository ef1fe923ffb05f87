"""Closed-loop benchmark: the expert and the edgecnn int8 policy at its measured latency, 45 ms (the reference
paper's CPU figure) and 100 ms on two held-out suites, plus harness speed with a policy in the loop.

    python -m bench.bench_closed_loop [--quick] [--bundle BUNDLE] [--routes 50] [--workers 2] [--name closed_loop]

Suites: ``default`` (edge-run's default suite, the ``eval`` control mix) and ``all_controlled`` (every
junction controlled, most of them all-way stops: the stop-compliance test). Each run reports success,
driving score, and stop-sign and red-light violations per approach (stop lines crossed).
Without ``--bundle`` it builds one the way a user would: edge-collect (town seeds 0..), the edgebc.bc
trainer (edgecnn + MLP), edgebc.export.export_bundle (int8, calibrated on the collected frames).
Targets: expert >= 99 % success; the policy >= 95 % success with zero collisions; >= 50x real time per
worker; on the all-controlled suite, stop signs run on <= 1 % of approaches at the measured latency and
<= 5 % at 100 ms.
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
#: The aggregate figures the result's summary table keeps per suite and run.
SUITES = ("default", "all_controlled")
RUNS = ("expert", "expert_100ms", "policy", "policy_45ms", "policy_100ms")
SUMMARY = ("success_rate_pct", "driving_score_mean", "collisions", "stop_signs", "stop_sign_approaches",
           "stop_sign_violation_pct", "red_lights", "light_approaches", "red_light_violation_pct", "km_driven")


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
    ap.add_argument("--name", default="closed_loop", help="result name: bench/results/NAME.json")
    ap.add_argument("--suites", default=",".join(SUITES), help=f"comma list of suites ({', '.join(SUITES)})")
    ap.add_argument("--runs", default=",".join(RUNS), help=f"comma list of drivers ({', '.join(RUNS)})")
    a = ap.parse_args(argv)
    routes = a.routes or (3 if a.quick else 50)

    from edgebc.runtime import load
    from edgebc.simharness.judge.evaluate import RunConfig, median_latency_ms, run_suite
    from edgebc.simharness.judge.suite import default_suite

    pick_suites, pick_runs = a.suites.split(","), a.runs.split(",")
    unknown = sorted(set(pick_suites) - set(SUITES)) + sorted(set(pick_runs) - set(RUNS))
    if unknown:
        ap.error(f"unknown suite or run: {', '.join(unknown)}")
    mixes = {"default": "eval", "all_controlled": "all"}  # the default is edge-run's own default suite
    suites = {k: default_suite(routes, controls=mixes[k]) for k in pick_suites}  # in the order asked for
    with tempfile.TemporaryDirectory(prefix="bench-closed-loop-") as tmp:
        t0 = time.perf_counter()
        work = Path(a.work or tmp)
        work.mkdir(parents=True, exist_ok=True)
        bundle = Path(a.bundle) if a.bundle else build_bundle(work, a.quick)
        build_s = time.perf_counter() - t0
        bundle_desc = str(a.bundle) if a.bundle else "built: edge-collect -> edgecnn+mlp -> int8"
        policy = load(bundle, threads=1)
        median = median_latency_ms(policy)

        def policy_run(latency_ms: float, source: str) -> RunConfig:
            return RunConfig(bundle=str(bundle), latency_ms=latency_ms, latency_source=source, plots=False)

        runs = {
            "expert": RunConfig(expert=True, plots=False, latency_source="none"),
            "expert_100ms": RunConfig(expert=True, plots=False, latency_ms=SLOW_DEVICE_LATENCY_MS,
                                      latency_source="fixed (what the physics allows at 100 ms)"),
            "policy": policy_run(median, "median measured at startup"),
            "policy_45ms": policy_run(PAPER_CPU_LATENCY_MS, "fixed (paper CPU)"),
            "policy_100ms": policy_run(SLOW_DEVICE_LATENCY_MS, "fixed (a ResNet50-class model on a Pi-class CPU)"),
        }
        runs = {k: runs[k] for k in pick_runs}
        out: dict[str, dict] = {}
        for suite_name, suite in suites.items():
            out[suite_name] = {}
            for name, cfg in runs.items():
                res = run_suite(suite, cfg, workers=a.workers, show_progress=False)
                agg, tim = res["aggregate"], res["timing"]
                out[suite_name][name] = {"latency_ms": cfg.latency_ms, "aggregate": agg,
                                         "timing": {k: v for k, v in tim.items() if k != "per_episode"}}
                print(f"{suite_name:14s} {name:12s} success {agg['success_rate_pct']:6.1f} %  "
                      f"DS {agg['driving_score_mean']:6.1f}  collisions {agg['collisions']}  "
                      f"stop signs run {agg['stop_signs']}/{agg['stop_sign_approaches']}  "
                      f"red lights run {agg['red_lights']}/{agg['light_approaches']}  "
                      f"{tim['realtime_factor_per_worker']}x real time", flush=True)
                _write(a, routes, pick_runs, suites, bundle_desc, build_s, median, out, complete=False)
    _write(a, routes, pick_runs, suites, bundle_desc, build_s, median, out, complete=True)
    return 0


def _write(a, routes, pick_runs, suites, bundle_desc, build_s, median, out, complete) -> None:
    """Write the result so far (after every run, so a long bench that is stopped keeps what it measured)."""

    def agg(suite: str, run: str) -> dict | None:
        return out.get(suite, {}).get(run, {}).get("aggregate")

    checks = {
        "expert_success_ge_99": lambda: agg("default", "expert")["success_rate_pct"] >= 99.0,
        "policy_success_ge_95": lambda: agg("default", "policy")["success_rate_pct"] >= 95.0,
        "policy_zero_collisions": lambda: agg("default", "policy")["collisions"] == 0,
        "realtime_ge_50x_per_worker": lambda: (
            out["default"]["policy"]["timing"]["realtime_factor_per_worker"] or 0) >= 50.0,
        "all_controlled_stop_signs_run_le_1pct_at_measured_latency": lambda: (
            agg("all_controlled", "policy")["stop_sign_violation_pct"] or 0.0) <= 1.0,
        "all_controlled_stop_signs_run_le_5pct_at_100ms": lambda: (
            agg("all_controlled", "policy_100ms")["stop_sign_violation_pct"] or 0.0) <= 5.0,
    }
    targets = {}
    for name, check in checks.items():
        try:
            targets[name] = check()
        except (KeyError, TypeError):  # that suite or run was not selected
            targets[name] = None
    table = {s: {k: {m: r["aggregate"].get(m) for m in SUMMARY} for k, r in v.items()} for s, v in out.items()}
    write_result(a.name, {
        "quick": a.quick, "routes": routes, "workers": a.workers, "runs_selected": pick_runs,
        "suites": {k: {"name": v.name, "controls": v.cases[0].controls} for k, v in suites.items()},
        "bundle": bundle_desc, "complete": complete,
        "bundle_build_s": round(build_s, 1), "median_latency_ms": median,
        "summary": table, "runs": out, "targets": targets,
        "note": "success = goal reached without a collision; latency_ms is the fixed in-loop delay per action; "
        "*_violation_pct = violations / stop lines of that kind crossed",
    })


if __name__ == "__main__":
    sys.exit(main())
