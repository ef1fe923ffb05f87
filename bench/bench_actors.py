"""Simulation speed with moving actors: control steps per second on one core with the expert, the
renderer and 20 walkers + 10 cars (the ``busy`` density) in a generated small town, with and without the
camera perception model and its tracks layer, against the same routes without actors, measured alternately
so host load hits all alike. Also the expert's endings.

``--before REV`` also runs the code of git revision REV (exported to a temporary folder) on the same
routes, route by route in turn with this tree's code, so a change is measured on the same host load.
Also edge-collect's labelled frames/s (one worker) without and with the actors.

    python -m bench.bench_actors [--quick] [--before REV]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from collections import Counter
from io import BytesIO
from pathlib import Path

from bench.common import write_result

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("runtime", "export", "simharness", "serve", "bc")


def drive(env, k: int) -> tuple[int, float, float, str, int, int]:
    """(steps, wall s, CPU s, termination, actors, at-fault collisions) of route ``k`` driven by the expert.
    CPU s is this process's own time: on a shared host it says what the code costs, wall s what it got."""
    obs, info = env.reset(seed=k, options={"route_index": k})
    steps, faults = 0, 0
    t0, c0 = time.perf_counter(), time.process_time()
    while True:
        obs, _, term, trunc, info = env.step(info["expert_action"])
        steps += 1
        faults += sum(1 for e in info["events"] if e["kind"] == "collision" and e.get("at_fault", True))
        if term or trunc:
            break
    return steps, time.perf_counter() - t0, time.process_time() - c0, info["termination"], len(info["actors"]), faults


def measure(routes, traffic: str) -> dict:
    """Per run (``none``, ``traffic``): steps, wall, endings, at-fault collisions, actors; runs alternate per route."""
    from edgebc.simharness.env import DrivingEnv
    from edgebc.simharness.world.render import ImageSpec
    from edgebc.simharness.world.town import generate_town

    town = generate_town(0, "small")
    # the target configuration: the same actors, seen through the camera perception model, with the
    # perceived-tracks layer drawn (line-of-sight rays, tracker, trails), as perceived-mode collection runs
    envs = {"none": DrivingEnv(town), traffic: DrivingEnv(town, traffic=traffic),
            f"{traffic}+perception": DrivingEnv(town, traffic=traffic, yield_cue="perceived", perception="camera",
                                                image_spec=ImageSpec(tracks=True))}
    tot = {name: {"steps": 0, "wall_s": 0.0, "cpu_s": 0.0, "ends": Counter(), "at_fault": 0, "actors": 0}
           for name in envs}
    try:
        for k in routes:
            for name, env in envs.items():
                steps, wall, cpu, end, n_act, faults = drive(env, k)
                t = tot[name]
                t["steps"] += steps
                t["wall_s"] += wall
                t["cpu_s"] += cpu
                t["ends"][end] += 1
                t["at_fault"] += faults
                t["actors"] = max(t["actors"], n_act)
    finally:
        for env in envs.values():
            env.close()
    return tot


def collect_rate(frames: int, traffic: str) -> dict:
    """edge-collect's labelled frames/s (one worker) without actors and with ``traffic``."""
    import shutil

    from edgebc.simharness.collect import collect

    out = {}
    for name, density in (("none", None), (traffic, traffic)):
        tmp = Path(tempfile.mkdtemp(prefix="bench_actors_collect."))
        try:
            t0 = time.perf_counter()
            collect(str(tmp / "ds"), frames=frames, town_seeds=[0], workers=1, seed=0, traffic=density,
                    show_progress=False)
            wall = time.perf_counter() - t0
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        out[name] = {"frames": frames, "wall_s": round(wall, 2), "frames_per_s": round(frames / wall, 1)}
    return out


def summarise(tot: dict) -> dict:
    return {name: {"steps": t["steps"], "wall_s": round(t["wall_s"], 2), "cpu_s": round(t["cpu_s"], 2),
                   "steps_per_s": round(t["steps"] / t["wall_s"], 1),
                   "steps_per_cpu_s": round(t["steps"] / t["cpu_s"], 1), "actors": t["actors"],
                   "terminations": dict(t["ends"]), "at_fault_collisions": t["at_fault"]}
            for name, t in tot.items()}


def _export(rev: str, into: Path) -> Path:
    """The packages of ``rev`` laid out as an importable ``edgebc`` under ``into`` (the PYTHONPATH to give)."""
    blob = subprocess.run(["git", "-C", str(REPO), "archive", rev, *PACKAGES], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(blob)) as tar:
        tar.extractall(into / "edgebc", filter="data")
    return into


def _worker(args: list[str], traffic: str, pythonpath: str | None) -> dict:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath  # ahead of the editable install's finder: that revision's edgebc
    out = subprocess.run([sys.executable, "-m", "bench.bench_actors", *args, "--traffic", traffic], cwd=REPO,
                         env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _add(into: dict, part: dict) -> None:
    for name, t in part.items():
        d = into.setdefault(name, {"steps": 0, "wall_s": 0.0, "cpu_s": 0.0, "ends": Counter(), "at_fault": 0,
                                   "actors": 0})
        d["steps"] += t["steps"]
        d["wall_s"] += t["wall_s"]
        d["cpu_s"] += t["cpu_s"]
        d["ends"].update(t["ends"])
        d["at_fault"] += t["at_fault"]
        d["actors"] = max(d["actors"], t["actors"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="4 routes instead of 12")
    ap.add_argument("--routes", type=int, default=None, help="routes to drive (default 12; quick 4)")
    ap.add_argument("--traffic", default="busy", help="density of the run with actors (default busy)")
    ap.add_argument("--before", metavar="REV", help="also measure git revision REV, route by route in turn")
    ap.add_argument("--collect-frames", type=int, default=None, help="edge-collect frames per run (1000; quick 300)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)  # internal: measure these routes, print JSON
    ap.add_argument("--worker-collect", type=int, help=argparse.SUPPRESS)  # internal: collect this many frames
    args = ap.parse_args(argv)
    if args.worker_collect is not None:
        print(json.dumps(collect_rate(args.worker_collect, args.traffic)))
        return 0
    if args.worker is not None:
        part = measure([int(k) for k in args.worker.split(",")], args.traffic)
        print(json.dumps({n: t | {"ends": dict(t["ends"])} for n, t in part.items()}))
        return 0
    routes = list(range(args.routes or (4 if args.quick else 12)))
    frames = args.collect_frames or (300 if args.quick else 1000)
    load = [os.getloadavg()[0]]
    if args.before is None:
        versions = {"after": summarise(measure(routes, args.traffic))}
        collecting = {"after": collect_rate(frames, args.traffic)}
    else:
        tot: dict[str, dict] = {"before": {}, "after": {}}
        with tempfile.TemporaryDirectory(prefix="bench_actors.") as tmp:
            old = str(_export(args.before, Path(tmp)))
            for k in routes:
                for version, path in (("before", old), ("after", None)):
                    _add(tot[version], _worker(["--worker", str(k)], args.traffic, path))
                load.append(os.getloadavg()[0])
            collecting = {v: _worker(["--worker-collect", str(frames)], args.traffic, path)
                          for v, path in (("before", old), ("after", None))}
        versions = {v: summarise(t) for v, t in tot.items()}
    for version, runs in versions.items():
        for name, r in runs.items():
            print(f"{version:>6} {name:>6}: {r['steps_per_s']:7.1f} control steps/s ({r['steps_per_cpu_s']:.1f} per "
                  f"CPU-s), {r['actors']} actors, "
                  f"endings {r['terminations']}, at-fault collisions {r['at_fault_collisions']}")
    for version, runs in collecting.items():
        print(f"{version:>6} edge-collect frames/s: " + ", ".join(f"{n} {r['frames_per_s']}" for n, r in runs.items()))
    runs = versions["after"]
    slow = runs["none"]["steps_per_s"] / runs[args.traffic]["steps_per_s"]
    result = {"quick": args.quick, "town": "generate_town(0, 'small')", "routes": len(routes),
              "traffic": args.traffic, "runs": runs, "slowdown_x": round(slow, 2),
              "collect_frames_per_s": collecting["after"],
              "loadavg_1m_during": {"min": min(load), "max": max(load), "samples": len(load)},
              "targets": {"none": ">= 2000 control steps/s per worker",
                          f"{args.traffic}+perception": ">= 1000 control steps/s per worker with 20 walkers + 10 "
                                                        "cars and the perception model on"}}
    if args.before is not None:
        result |= {"before_rev": args.before, "before": versions["before"],
                   "before_collect_frames_per_s": collecting["before"],
                   "speedup_x": {name: round(runs[name]["steps_per_s"] / versions["before"][name]["steps_per_s"], 2)
                                 for name in runs},
                   "speedup_per_cpu_s_x": {name: round(runs[name]["steps_per_cpu_s"]
                                                       / versions["before"][name]["steps_per_cpu_s"], 2)
                                           for name in runs}}
    write_result("actors", result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
