"""Simulation speed with moving actors: control steps per second on one core with the expert, the
renderer and 20 walkers + 10 cars (the ``busy`` density) in a generated small town, with and without the
camera perception model and its tracks layer, against the same routes without actors, measured alternately
so host load hits all alike. Also the expert's endings.

``--before REV`` also runs the code of git revision REV on the same routes. That revision is exported to a
temporary folder as the package ``edgebc_before`` and imported beside this tree's ``edgebc`` in the same
process; the two step their envs in turn, one control step each, so both meet the same host load within
milliseconds. (Alternating whole routes in subprocesses measured ±10 % between identical trees on this
shared host: its speed drifts over seconds.) The two must drive the same steps; the run stops if not.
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


def _envs(pkg: str, traffic: str) -> dict:
    """The three runs' envs (``none``, ``traffic``, ``traffic+perception``) built from package ``pkg``."""
    import importlib

    DrivingEnv = importlib.import_module(f"{pkg}.simharness.env").DrivingEnv
    ImageSpec = importlib.import_module(f"{pkg}.simharness.world.render").ImageSpec
    town = importlib.import_module(f"{pkg}.simharness.world.town").generate_town(0, "small")
    # the target configuration: the same actors, seen through the camera perception model, with the
    # perceived-tracks layer drawn (line-of-sight rays, tracker, trails), as perceived-mode collection runs
    return {"none": DrivingEnv(town), traffic: DrivingEnv(town, traffic=traffic),
            f"{traffic}+perception": DrivingEnv(town, traffic=traffic, yield_cue="perceived", perception="camera",
                                                image_spec=ImageSpec(tracks=True))}


def measure(routes, traffic: str, packages: tuple[str, ...] = ("edgebc",), load: list | None = None) -> dict:
    """Per package, per run (``none``, ``traffic``, ``traffic+perception``): steps, wall s, CPU s, endings,
    at-fault collisions, actors. Every route is driven by the expert in every run; the packages' envs step in
    turn, one control step each. CPU s is this process's own time around each ``step``: on a shared host it
    says what the code costs, wall s what it got."""
    envs = {pkg: _envs(pkg, traffic) for pkg in packages}
    runs = list(envs[packages[0]])
    tot = {pkg: {name: {"steps": 0, "wall_s": 0.0, "cpu_s": 0.0, "ends": Counter(), "at_fault": 0, "actors": 0}
                 for name in runs} for pkg in packages}
    clock, cpu = time.perf_counter, time.process_time
    try:
        for k in routes:
            for name in runs:
                info = {pkg: envs[pkg][name].reset(seed=k, options={"route_index": k})[1] for pkg in packages}
                live = list(packages)
                while live:
                    for pkg in list(live):
                        t, env = tot[pkg][name], envs[pkg][name]
                        w0, c0 = clock(), cpu()
                        _, _, term, trunc, info[pkg] = env.step(info[pkg]["expert_action"])
                        t["cpu_s"] += cpu() - c0
                        t["wall_s"] += clock() - w0
                        t["steps"] += 1
                        t["at_fault"] += sum(1 for e in info[pkg]["events"]
                                             if e["kind"] == "collision" and e.get("at_fault", True))
                        if term or trunc:
                            live.remove(pkg)
                            t["ends"][info[pkg]["termination"]] += 1
                            t["actors"] = max(t["actors"], len(info[pkg]["actors"]))
                steps = {pkg: tot[pkg][name]["steps"] for pkg in packages}
                if len(set(steps.values())) > 1:
                    raise SystemExit(f"route {k}, {name}: the revisions drove different steps {steps}; "
                                     "a speed comparison needs the same episodes")
            if load is not None:
                load.append(os.getloadavg()[0])
    finally:
        for by_run in envs.values():
            for env in by_run.values():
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


def _export(rev: str, into: Path, name: str = "edgebc_before") -> None:
    """The packages of ``rev`` laid out under ``into`` as an importable package ``name``: ``edgebc.`` in its
    imports becomes ``name.``, so it loads beside this tree's ``edgebc`` (put ``into`` on sys.path). With
    ``name="edgebc"`` it is that revision's edgebc, for a process given ``into`` as its PYTHONPATH."""
    import re

    blob = subprocess.run(["git", "-C", str(REPO), "archive", rev, *PACKAGES], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(blob)) as tar:
        tar.extractall(into / name, filter="data")
    (into / name / "__init__.py").write_text("")
    for f in (into / name).rglob("*.py"):
        text = f.read_text()
        renamed = re.sub(r"\bedgebc\.", f"{name}.", text)
        if renamed != text:
            f.write_text(renamed)


def _collect_worker(frames: int, traffic: str, pythonpath: str | None) -> dict:
    """edge-collect's rate in a fresh process (of revision ``pythonpath``'s edgebc, if given)."""
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath  # ahead of the editable install's finder: that revision's edgebc
    out = subprocess.run([sys.executable, "-m", "bench.bench_actors", "--worker-collect", str(frames),
                          "--traffic", traffic], cwd=REPO, env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="4 routes instead of 12")
    ap.add_argument("--routes", type=int, default=None, help="routes to drive (default 12; quick 4)")
    ap.add_argument("--traffic", default="busy", help="density of the run with actors (default busy)")
    ap.add_argument("--before", metavar="REV",
                    help="also measure git revision REV in the same process, a control step of each in turn")
    ap.add_argument("--collect-frames", type=int, default=None, help="edge-collect frames per run (1000; quick 300)")
    ap.add_argument("--worker-collect", type=int, help=argparse.SUPPRESS)  # internal: collect this many frames
    args = ap.parse_args(argv)
    if args.worker_collect is not None:
        print(json.dumps(collect_rate(args.worker_collect, args.traffic)))
        return 0
    routes = list(range(args.routes or (4 if args.quick else 12)))
    frames = args.collect_frames or (300 if args.quick else 1000)
    load = [os.getloadavg()[0]]
    if args.before is None:
        versions = {"after": summarise(measure(routes, args.traffic, load=load)["edgebc"])}
        collecting = {"after": collect_rate(frames, args.traffic)}
    else:
        with tempfile.TemporaryDirectory(prefix="bench_actors.") as tmp:
            _export(args.before, Path(tmp))
            sys.path.insert(0, tmp)
            tot = measure(routes, args.traffic, ("edgebc_before", "edgebc"), load)
            old = tmp + "/plain"  # edge-collect runs in its own process: there the revision is plain edgebc
            _export(args.before, Path(old), name="edgebc")
            collecting = {v: _collect_worker(frames, args.traffic, path) for v, path in (("before", old),
                                                                                        ("after", None))}
        versions = {"before": summarise(tot["edgebc_before"]), "after": summarise(tot["edgebc"])}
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
