"""edge-sweep throughput on this host: episodes/s on the process and Ray backends at 1 and 2 workers, and Ray's
per-task overhead (a no-op task's round trip, no-op tasks/s through the pool, and the extra wall time per episode).

    python -m bench.bench_sweep [--quick] [--episodes 6] [--repeat 2]

Each backend runs the same expert sweep (full-length routes in held-out towns) through ``run_sweep``, the code
``edge-sweep`` runs. The Ray runs use a private local instance (``num_cpus`` = workers), started before the
clock and timed on its own. The estimate block projects a 10,000-episode sweep onto N nodes from these figures.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from bench.common import write_result
from edgebc.simharness.judge.sweep import run_sweep
from edgebc.simharness.judge.sweepspec import load_sweep
from edgebc.simharness.pool import Backend, Worker, ray_session, run_tasks


def _noop(worker: Worker, x):
    return x


def _sweep_file(tmp: Path, episodes: int, max_time_s: float | None) -> Path:
    towns = max(1, episodes // 3)
    run = f"[run]\nmax_time_s = {max_time_s}\n" if max_time_s else ""
    text = (f'name = "bench"\npolicies = ["expert"]\n[suite]\ntown_seeds = "1000-{1000 + towns - 1}"\n'
            f"routes_per_town = {-(-episodes // towns)}\n{run}")
    p = tmp / "sweep.toml"
    p.write_text(text)
    return p


def _one(spec: Path, tmp: Path, backend: Backend) -> dict:
    out = tmp / f"out-{backend.kind}-{backend.workers}"
    load = os.getloadavg()[0]  # other users of a shared host show here: the figures below are theirs too
    t0 = time.perf_counter()
    res = run_sweep(load_sweep(spec), out, backend, show_progress=False)
    wall = time.perf_counter() - t0
    recs = [line for line in (out / "episodes.jsonl").read_text().splitlines()]
    import json

    timings = [json.loads(r)["timing"] for r in recs]
    busy = sum(t["wall_s"] for t in timings)
    cpu = sum(t["task_cpu_s"] for t in timings)
    steps = sum(t["steps"] for t in timings)
    shutil.rmtree(out, ignore_errors=True)
    n = res["episodes"]
    return {"backend": backend.kind, "workers": backend.workers, "episodes": n, "errors": res["errors"],
            "wall_s": round(wall, 2), "episodes_per_s": round(n / wall, 3), "steps": steps,
            "episode_busy_s_mean": round(busy / n, 3), "episode_cpu_s_mean": round(cpu / n, 3),
            "steps_per_s_per_worker": round(steps / busy, 1),
            "load_avg_1min_before": round(load, 2)}


def ray_overhead(rounds: int, tasks: int) -> dict:
    """Round trip of one no-op Ray task (sequential), and no-op tasks/s through ``run_tasks`` (2 workers)."""
    ray, _ = ray_session(2)
    f = ray.remote(num_cpus=1)(lambda: None)
    ray.get([f.remote() for _ in range(4)])  # workers started
    t0 = time.perf_counter()
    for _ in range(rounds):
        ray.get(f.remote())
    rt = (time.perf_counter() - t0) / rounds
    list(run_tasks(_noop, range(8), Backend("ray", 2)))  # warm
    t0 = time.perf_counter()
    list(run_tasks(_noop, range(tasks), Backend("ray", 2)))
    pool_s = (time.perf_counter() - t0) / tasks
    t0 = time.perf_counter()
    list(run_tasks(_noop, range(tasks), Backend("process", 2)))
    proc_s = (time.perf_counter() - t0) / tasks
    return {"noop_round_trip_ms": round(1e3 * rt, 2), "noop_tasks": tasks,
            "pool_noop_ms_per_task_ray_2w": round(1e3 * pool_s, 2),
            "pool_noop_ms_per_task_process_2w_incl_spawn": round(1e3 * proc_s, 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 short episodes per run instead of full routes")
    ap.add_argument("--episodes", type=int, default=6, help="episodes per backend run")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each backend (the best is summarised)")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    episodes = 2 if args.quick else args.episodes
    tmp = Path(tempfile.mkdtemp(prefix="bench_sweep."))
    runs, ray_init, overhead = [], [], {}
    try:
        spec = _sweep_file(tmp, episodes, 10.0 if args.quick else None)
        for rep in range(args.repeat):  # interleaved, so a change in the host's load hits every backend alike
            for w in (1, 2):
                runs.append(_one(spec, tmp, Backend("process", w)))
                print(runs[-1], flush=True)
            for w in (1, 2):
                t0 = time.perf_counter()
                ray, _ = ray_session(w)  # started before the clock; run_sweep reuses it
                ray_init.append(round(time.perf_counter() - t0, 2))
                try:
                    runs.append(_one(spec, tmp, Backend("ray", w)))
                    print(runs[-1], flush=True)
                    if w == 2 and rep == 0:
                        overhead = ray_overhead(rounds=50 if args.quick else 200, tasks=40 if args.quick else 200)
                finally:
                    ray.shutdown()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    best = {}
    for r in runs:  # the least disturbed of the repeats
        k = f"{r['backend']}_{r['workers']}w"
        if k not in best or r["episodes_per_s"] > best[k]["episodes_per_s"]:
            best[k] = r
    keep = ("episodes_per_s", "episode_busy_s_mean", "episode_cpu_s_mean", "wall_s")
    summary = {k: {f: r[f] for f in keep} for k, r in sorted(best.items())}
    extra = {f"{w}w": round(best[f"ray_{w}w"]["wall_s"] / episodes - best[f"process_{w}w"]["wall_s"] / episodes, 3)
             for w in (1, 2)}
    overhead |= {"ray_local_init_s": ray_init, "ray_minus_process_wall_s_per_episode_best": extra}
    # Projection: episodes split over N nodes x C cores, each costing its CPU time (the same on every backend;
    # the wall time on a shared host also holds the waits for a core) plus Ray's per-task round trip.
    cpu = sorted(r["episode_cpu_s_mean"] for r in runs)
    cost = cpu[len(cpu) // 2] + overhead["noop_round_trip_ms"] / 1e3
    est = {f"{n}_nodes_x_2_cores_min": round(10_000 * cost / (n * 2) / 60, 1) for n in (1, 4, 16, 64)}
    result = {"quick": args.quick, "episodes_per_run": episodes, "best": summary, "runs": runs,
              "ray_overhead": overhead,
              "estimate_10k_episodes": {"episode_cost_s": round(cost, 3), **est,
                                        "formula": "10000 * (median episode CPU s + Ray round trip) / (nodes * cores)"}}
    print(result["best"], result["ray_overhead"], result["estimate_10k_episodes"], sep="\n")
    write_result("sweep", result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
