"""What the active safety filter costs per control step: the runtime check (``SafetyGate.check``, and
``SafetyFilter.filter`` passing a decision through or overriding it) and the simulated range sensors
(one ``rayTestBatch`` per step in a generated town).

    python -m bench.bench_safety_filter [--quick]

Per-call times are each call timed on its own with ``perf_counter_ns`` minus the timer's own median cost, so
p50/p99 are per call, not a batch mean divided down.
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from bench.common import write_result
from edgebc.runtime.policy import Decision
from edgebc.runtime.safety import SafetyFilter, SafetyFilterConfig, SafetyGate


def _timer_ns(n: int) -> float:
    clock = time.perf_counter_ns
    d = []
    for _ in range(n):
        t0 = clock()
        d.append(clock() - t0)
    return float(np.median(d))


def per_call_us(fn, args: list, timer_ns: float) -> dict:
    clock = time.perf_counter_ns
    for a in args[:200]:  # warm-up
        fn(*a)
    d = np.empty(len(args))
    for i, a in enumerate(args):
        t0 = clock()
        fn(*a)
        d[i] = clock() - t0
    us = np.maximum(d - timer_ns, 0.0) / 1e3
    return {"calls": len(args), "p50_us": round(float(np.percentile(us, 50)), 3),
            "p90_us": round(float(np.percentile(us, 90)), 3), "p99_us": round(float(np.percentile(us, 99)), 3),
            "mean_us": round(float(us.mean()), 3)}


def readings(n: int, seed: int = 0) -> list[tuple[list[float], float]]:
    """A drive's worth of (ranges, speed): mostly open road, now and then an echo closing in."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        r = [math.inf if rng.random() < 0.6 else float(rng.uniform(0.2, 4.0)) for _ in range(5)]
        out.append((r, float(rng.uniform(0.0, 5.6))))
    return out


def sensor_cost(steps: int) -> dict:
    from edgebc.simharness.env import DrivingEnv
    from edgebc.simharness.world.sensors import RANGE_SENSOR_PRESETS
    from edgebc.simharness.world.town import generate_town

    out = {}
    for name, spec in RANGE_SENSOR_PRESETS.items():
        with DrivingEnv(generate_town(1000), range_sensors=spec) as env:
            env.reset(seed=0, options={"route_index": 0})
            st, sens = env.state, env.range_sensors
            for _ in range(50):
                sens.read(env.world, st.x, st.y, st.yaw)
            d = []
            for _ in range(steps):
                t0 = time.perf_counter_ns()
                sens.read(env.world, st.x, st.y, st.yaw)
                d.append(time.perf_counter_ns() - t0)
            us = np.asarray(d) / 1e3
            out[name] = {"rays": len(spec.angles_deg) * spec.rays_per_beam, "steps": steps,
                         "p50_us": round(float(np.percentile(us, 50)), 2),
                         "p99_us": round(float(np.percentile(us, 99)), 2)}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_safety_filter", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer calls (a smoke run)")
    a = p.parse_args(argv)
    n = 20_000 if a.quick else 200_000
    timer = _timer_ns(50_000)
    stream = readings(n)
    cfg = SafetyFilterConfig()
    gate = SafetyGate(cfg)
    f = SafetyFilter(None, cfg)
    fwd = Decision("forward", 0, np.array([1, 0, 0, 0], np.float32), 0.1)
    always_close = [([math.inf, math.inf, 0.5, math.inf, math.inf], 3.0)] * n
    result = {
        "quick": a.quick,
        "timer_overhead_ns": timer,
        "config": cfg.to_dict() | {"beam_angles_deg": list(cfg.beam_angles_deg)},
        "gate_check": per_call_us(gate.check, stream, timer),
        "filter_mixed_stream": per_call_us(lambda r, v: f.filter(fwd, r, v), stream, timer),
        "filter_override": per_call_us(lambda r, v: f.filter(fwd, r, v), always_close, timer),
        "range_sensors_read": sensor_cost(500 if a.quick else 5000),
    }
    for k in ("gate_check", "filter_mixed_stream", "filter_override"):
        print(f"{k:22s} p50 {result[k]['p50_us']:.3f} us  p99 {result[k]['p99_us']:.3f} us")
    for k, v in result["range_sensors_read"].items():
        print(f"sensors {k:14s} {v['rays']} rays: p50 {v['p50_us']:.1f} us  p99 {v['p99_us']:.1f} us")
    write_result("safety_filter", result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
