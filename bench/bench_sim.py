"""Simulation speed with the expert and the renderer in the loop (control steps per second on one core),
and the expert's route success rate, which is what makes the harness fit to judge a policy.

    python -m bench.bench_sim [--quick]

Also compares the physics rate chosen (120 Hz) with 240 Hz: speed, and the braking distance from 20 km/h; and
cheaper solver settings than the one in use (PyBullet's: 50 iterations, residual threshold 1e-7, so every iteration
runs): an early stop at residual 1e-4 or 1e-3, and fewer iterations. For each, how far a scripted ride (accelerate,
brake to rest, turn both ways, stop and go) strays from the 240 Hz ride, how far a straight 275 m ride with no
steering strays sideways (the physics' own drift), and the CPU time of one substep.
``--solver-only`` runs just that (``results/sim_solver.json``).
"""
from __future__ import annotations

import argparse
import time
from collections import Counter

import numpy as np

from bench.common import write_result
from edgebc.runtime.actions import Action
from edgebc.simharness.env import DrivingEnv
from edgebc.simharness.world.town import generate_town, t_junction

F, L, R, S = Action.FORWARD, Action.LEFT, Action.RIGHT, Action.STOP
#: The scripted ride of the solver comparison: 31 s of driving on a straight 300 m arm.
#: The straight ride: 50 s of forward on the same arm (275 m), then a stop. Nothing steers, so how far the
#: scooter strays sideways is the physics' own drift.
STRAIGHT = [F] * 500 + [S] * 40
RIDE = [F] * 50 + [S] * 25 + [F] * 40 + [L] * 8 + [F] * 10 + [R] * 8 + [F] * 30 + [S] * 5 + [F] * 5 + [S] * 30 \
    + [F] * 60 + [R] * 6 + [L] * 6 + [S] * 30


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


def time_physics(env: DrivingEnv):
    """Wrap ``env``'s physics step in a CPU timer; returns a function giving the mean microseconds a substep."""
    step, n, cpu = env.world.step_physics, [0], [0.0]

    def timed():
        t = time.process_time()
        step()
        cpu[0] += time.process_time() - t
        n[0] += 1

    env.world.step_physics = timed
    return lambda: 1e6 * cpu[0] / max(1, n[0])


def ride(physics_hz: float, solver: dict, actions=RIDE) -> tuple[np.ndarray, float]:
    """(x, y, speed) after each step of ``actions`` (``RIDE``) on the straight 300 m arm of a T-junction, along
    y = -1.75, with PyBullet engine parameters ``solver``, and the mean CPU microseconds of one physics substep."""
    import pybullet as p

    with DrivingEnv(t_junction(arm_m=150), physics_hz=physics_hz, max_time_s=200) as env:
        env.reset(options={"route": ((-145.0, -1.75), (145.0, -1.75))})
        p.setPhysicsEngineParameter(**solver, physicsClientId=env.world.client)
        us = time_physics(env)
        out = []
        for a in actions:
            info = env.step(a)[4]
            out.append((info["x"], info["y"], info["speed"]))
        return np.array(out), us()


def closed_loop_us(solver: dict, routes=(1, 2)) -> float:
    """Mean CPU microseconds of one physics substep while the expert drives ``routes`` of small town 0."""
    import pybullet as p

    with DrivingEnv(generate_town(0, "small")) as env:
        us = time_physics(env)
        for k in routes:
            obs, info = env.reset(seed=k, options={"route_index": k})
            p.setPhysicsEngineParameter(**solver, physicsClientId=env.world.client)  # reset() rebuilt the world
            while True:
                obs, _, term, trunc, info = env.step(info["expert_action"])
                if term or trunc:
                    break
        return us()


def solver_comparison() -> dict:
    """Each solver setting's ride against the 240 Hz, full-solver ride: largest position and speed gap."""
    cases = {"240 Hz, residual 1e-7 (reference)": (240.0, {"solverResidualThreshold": 1e-7}),
             "120 Hz, residual 1e-7 (in use)": (120.0, {"solverResidualThreshold": 1e-7}),
             "120 Hz, residual 1e-4": (120.0, {"solverResidualThreshold": 1e-4}),
             "120 Hz, residual 1e-3": (120.0, {"solverResidualThreshold": 1e-3}),
             "120 Hz, 20 iterations": (120.0, {"solverResidualThreshold": 1e-7, "numSolverIterations": 20}),
             "120 Hz, 10 iterations": (120.0, {"solverResidualThreshold": 1e-7, "numSolverIterations": 10})}
    rides = {name: ride(hz, solver) for name, (hz, solver) in cases.items()}
    ref = rides[next(iter(cases))][0]
    out = {}
    for name, (tr, us) in rides.items():
        hz, solver = cases[name]
        straight = ride(hz, solver, STRAIGHT)[0]
        out[name] = {"max_position_gap_cm": round(100 * float(np.hypot(*(tr[:, :2] - ref[:, :2]).T).max()), 2),
                     "max_speed_gap_m_s": round(float(np.abs(tr[:, 2] - ref[:, 2]).max()), 3),
                     "straight_ride_max_sideways_cm": round(100 * float(np.abs(straight[:, 1] + 1.75).max()), 1),
                     "us_per_substep_ride": round(us, 1),
                     "us_per_substep_expert_routes": round(closed_loop_us(solver), 1) if hz == 120.0 else None}
        print(f"  {name}: {out[name]['max_position_gap_cm']} cm, {out[name]['max_speed_gap_m_s']} m/s from the "
              f"reference; {out[name]['straight_ride_max_sideways_cm']} cm sideways on the straight ride; "
              f"{out[name]['us_per_substep_ride']} us a substep on the ride, "
              f"{out[name]['us_per_substep_expert_routes']} on two expert routes")
    return out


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
    ap.add_argument("--solver-only", action="store_true", help="only the solver comparison (results/sim_solver.json)")
    args = ap.parse_args(argv)
    print(f"solver: a {len(RIDE) / 10:.0f} s scripted ride against 240 Hz with the full solver")
    solver = solver_comparison()
    if args.solver_only:
        write_result("sim_solver", {"ride_s": len(RIDE) / 10, "solver": solver})
        return 0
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
        "solver": solver,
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
