"""Cost of scoring one episode with actors: ``Trace.record`` per step and ``score_episode`` (collisions,
time-to-collision with every actor, near misses, comfort, over-speed) on a synthetic 1,000-step episode with
30 actors (20 walkers, 10 cars) moving at constant velocity around a scooter driving a straight line.

    python -m bench.bench_scoring [--quick] [--steps 1000] [--actors 30] [--repeats 5]

Runs in one process, one thread (OMP_NUM_THREADS=1 recommended). Target: scoring stays well under the
episode's own simulation time (1,000 steps at >= 500 steps/s is >= 2 s), i.e. under 100 ms.
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import time

import numpy as np

from bench.common import write_result
from edgebc.simharness.judge.scoring import Trace, score_episode


def synthetic_infos(steps: int, n_actors: int, seed: int = 0) -> list[dict]:
    """Env-like info dicts: the scooter at 4 m/s along +x, walkers crossing and cars oncoming near its path."""
    rng = np.random.default_rng(seed)
    n_cars = n_actors // 3
    kinds = ["vehicle"] * n_cars + ["pedestrian"] * (n_actors - n_cars)
    start = np.stack([rng.uniform(0, 4 * 0.1 * steps, n_actors), rng.uniform(-15, 15, n_actors)], 1)
    vel = np.where(np.array(kinds)[:, None] == "vehicle", [[-8.0, 0.0]], [[0.0, 1.4]]) * rng.uniform(0.5, 1.2,
                                                                                                    (n_actors, 1))
    infos = []
    for i in range(steps):
        t = 0.1 * i
        pos = start + vel * t
        actors = [{"id": j, "kind": k, "x": round(float(pos[j, 0]), 3), "y": round(float(pos[j, 1]), 3),
                   "yaw": round(math.atan2(vel[j, 1], vel[j, 0]), 4), "vx": round(float(vel[j, 0]), 3),
                   "vy": round(float(vel[j, 1]), 3), "length": 4.5 if k == "vehicle" else 0.7,
                   "width": 1.8 if k == "vehicle" else 0.7} for j, k in enumerate(kinds)]
        infos.append({"t": t, "x": 0.4 * i, "y": 0.0, "yaw": 0.0, "speed": 4.0, "actors": actors,
                      "footprint_m": [1.0, 0.24], "speed_limit_kmh": 20.0, "events": [], "completion": i / steps,
                      "route_length_m": 0.4 * steps})
    return infos


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_scoring", description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--actors", type=int, default=30)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="200 steps, 2 repeats")
    a = p.parse_args(argv)
    steps, repeats = (200, 2) if a.quick else (a.steps, a.repeats)
    infos = synthetic_infos(steps, a.actors)
    record_ms, score_ms = [], []
    for _ in range(repeats):
        tr = Trace()
        t0 = time.perf_counter()
        for info in infos:
            tr.record(info, 0)
        t1 = time.perf_counter()
        r = score_episode(tr, "bench")
        t2 = time.perf_counter()
        record_ms.append(1e3 * (t1 - t0))
        score_ms.append(1e3 * (t2 - t1))
    result = {
        "quick": a.quick,
        "steps": steps,
        "actors": a.actors,
        "repeats": repeats,
        "record_ms_per_episode_median": round(statistics.median(record_ms), 2),
        "score_ms_per_episode_median": round(statistics.median(score_ms), 2),
        "score_ms_per_episode_min": round(min(score_ms), 2),
        "near_misses_found": r.safety["near_misses_n"],
        "ttc_min_s": r.safety["ttc_min_s"],
    }
    print(result)
    write_result("scoring", result)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
