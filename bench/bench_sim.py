"""Simulation speed with the expert and the renderer in the loop (control steps per second on one core),
and the expert's route success rate, which is what makes the harness fit to judge a policy.

    python -m bench.bench_sim [--quick]

Also compares the physics rate chosen (120 Hz) with 240 Hz: speed, and the braking distance from 20 km/h.
"""
from __future__ import annotations

import argparse
import time
from collections import Counter

from bench.common import write_result
from edgebc.runtime.actions import Action
from edgebc.simharness.env import DrivingEnv
from edgebc.simharness.world.town import generate_town, t_junction


def drive_routes(env: DrivingEnv, routes: range) -> dict:
    steps, ends, bad, per_route = 0, Counter(), 0, []
    t0 = time.perf_counter()
    for k in routes:
        obs, info = env.reset(options={"route_index": k})
        events = []
        while True:
            obs, _, term, trunc, info = env.step(info["expert_action"])
            steps += 1
            events += info["events"]
            if term or trunc:
                break
        ends[info["termination"]] += 1
        clean = info["termination"] == "goal" and not events
        bad += not clean
        per_route.append(
            {"route": k, "termination": info["termination"], "events": events, "length_m": info["route_length_m"]}
        )
    wall = time.perf_counter() - t0
    return {
        "steps": steps,
        "wall_s": wall,
        "terminations": dict(ends),
        "routes": len(routes),
        "failed": bad,
        "failures": [r for r in per_route if r["termination"] != "goal" or r["events"]],
    }


def braking_distance(physics_hz: float) -> tuple[float, float]:
    with DrivingEnv(t_junction(arm_m=80), physics_hz=physics_hz) as env:
        env.reset(options={"route": ((-75.0, -1.75), (75.0, -1.75))})
        for _ in range(60):
            info = env.step(Action.FORWARD)[4]
        x0, v0 = info["x"], info["speed"]
        while abs(info["speed"]) > 0.01:
            info = env.step(Action.STOP)[4]
        return info["x"] - x0, v0


def steps_per_s(physics_hz: float, n_steps: int) -> float:
    with DrivingEnv(generate_town(0), physics_hz=physics_hz) as env:
        done, k, t0 = 0, 0, time.perf_counter()
        while done < n_steps:
            obs, info = env.reset(options={"route_index": k})
            k += 1
            while done < n_steps:
                obs, _, term, trunc, info = env.step(info["expert_action"])
                done += 1
                if term or trunc:
                    break
        return done / (time.perf_counter() - t0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="10 routes in 2 towns instead of 100 in 5")
    args = ap.parse_args(argv)
    towns, per_town = ((0, 1), 5) if args.quick else ((0, 1, 2, 3, 4), 20)
    runs = {}
    total = {"steps": 0, "wall_s": 0.0, "routes": 0, "failed": 0}
    for seed in towns:
        with DrivingEnv(generate_town(seed)) as env:
            r = drive_routes(env, range(per_town))
        runs[f"small/{seed}"] = r
        for key in total:
            total[key] += r[key]
    rate = {hz: steps_per_s(hz, 1000 if args.quick else 5000) for hz in (120.0, 240.0)}
    brake = {hz: braking_distance(hz) for hz in (120.0, 240.0)}
    result = {
        "quick": args.quick,
        "control_hz": 10.0,
        "physics_hz": 120.0,
        "steps_per_s_per_core": round(total["steps"] / total["wall_s"], 1),
        "target_steps_per_s": 500,
        "expert_routes": total["routes"],
        "expert_clean_routes": total["routes"] - total["failed"],
        "expert_success": round(1 - total["failed"] / max(1, total["routes"]), 4),
        "physics_rate_comparison": {
            f"{int(hz)}Hz": {
                "steps_per_s": round(rate[hz], 1),
                "brake_from_m_s": round(brake[hz][1], 3),
                "braking_distance_m": round(brake[hz][0], 3),
            }
            for hz in rate
        },
        "towns": runs,
    }
    print(f"expert + renderer: {result['steps_per_s_per_core']} control steps/s on one core (target 500)")
    print(
        f"expert: {result['expert_clean_routes']}/{result['expert_routes']} routes clean (goal, no collision or "
        "infraction)"
    )
    for k, v in result["physics_rate_comparison"].items():
        print(
            f"  physics {k}: {v['steps_per_s']} steps/s, braking from {v['brake_from_m_s']} m/s in "
            f"{v['braking_distance_m']} m"
        )
    write_result("sim", result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
