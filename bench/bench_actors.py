"""Simulation speed with moving actors: control steps per second on one core with the expert, the
renderer and 20 walkers + 10 cars (the ``busy`` density) in a generated small town, against the same
routes without actors, measured alternately so host load hits both alike. Also the expert's endings.

    python -m bench.bench_actors [--quick]
"""
from __future__ import annotations

import argparse
import time
from collections import Counter

from bench.common import write_result
from edgebc.simharness.env import DrivingEnv
from edgebc.simharness.world.town import generate_town


def drive(env: DrivingEnv, k: int) -> tuple[int, float, str, int, int]:
    """(steps, wall s, termination, actors, at-fault collisions) of route ``k`` driven by the expert."""
    obs, info = env.reset(seed=k, options={"route_index": k})
    steps, faults = 0, 0
    t0 = time.perf_counter()
    while True:
        obs, _, term, trunc, info = env.step(info["expert_action"])
        steps += 1
        faults += sum(1 for e in info["events"] if e["kind"] == "collision" and e.get("at_fault", True))
        if term or trunc:
            break
    return steps, time.perf_counter() - t0, info["termination"], len(info["actors"]), faults


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="4 routes instead of 12")
    ap.add_argument("--traffic", default="busy", help="density of the run with actors (default busy)")
    args = ap.parse_args(argv)
    routes = range(4 if args.quick else 12)
    town = generate_town(0, "small")
    envs = {"none": DrivingEnv(town), args.traffic: DrivingEnv(town, traffic=args.traffic)}
    tot = {name: {"steps": 0, "wall_s": 0.0, "ends": Counter(), "at_fault": 0, "actors": 0} for name in envs}
    try:
        for k in routes:
            for name, env in envs.items():
                steps, wall, end, n_act, faults = drive(env, k)
                t = tot[name]
                t["steps"] += steps
                t["wall_s"] += wall
                t["ends"][end] += 1
                t["at_fault"] += faults
                t["actors"] = max(t["actors"], n_act)
    finally:
        for env in envs.values():
            env.close()
    runs = {
        name: {"steps": t["steps"], "wall_s": round(t["wall_s"], 2),
               "steps_per_s": round(t["steps"] / t["wall_s"], 1), "actors": t["actors"],
               "terminations": dict(t["ends"]), "at_fault_collisions": t["at_fault"]}
        for name, t in tot.items()
    }
    for name, r in runs.items():
        print(f"{name:>6}: {r['steps_per_s']:7.1f} control steps/s, {r['actors']} actors, endings {r['terminations']}, "
              f"at-fault collisions {r['at_fault_collisions']}")
    slow = runs["none"]["steps_per_s"] / runs[args.traffic]["steps_per_s"]
    write_result("actors", {"quick": args.quick, "town": "generate_town(0, 'small')", "routes": len(routes),
                            "traffic": args.traffic, "runs": runs, "slowdown_x": round(slow, 2),
                            "target": ">= 500 control steps/s per core with 20 walkers + 10 cars"})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
