"""Parked-car benchmark: the expert on towns with 4-5 m cars parked at the curb, and with the same cars moved
onto their lane's centreline (where they fill it), so a route must swing around a car or keep off its lane.

    python -m bench.bench_parked [--quick] [--towns 5] [--cars 4] [--routes 10] [--before EDGE_RUN]

The towns are generated ones (seeds 1000 up, small scale; ``midlane`` keeps only the moved cars that leave
the town routable), written as version-1 layouts without slow zones, so an older edge-run (``--before``,
e.g. another checkout's ``.venv/bin/edge-run``) drives exactly the same towns and routes for comparison.
Target: the expert reaches the goal on >= 99 % of routes, with no collision.
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

from bench.common import write_result

FIRST_SEED = 1000  # the held-out towns (edge-run's default suite starts here)


def write_towns(out: Path, towns: int, cars: int) -> list[tuple[str, int, Path]]:
    """(suite, town seed, layout file) for every town written to ``out``."""
    from edgebc.simharness.world.roads import RoadNetwork
    from edgebc.simharness.world.town import generate_town

    def v1(layout) -> dict:
        d = layout.to_dict()
        d.pop("speed_zones", None)
        return d | {"format_version": 1}

    files = []
    for seed in range(FIRST_SEED, FIRST_SEED + towns):
        curb = generate_town(seed, obstacles=cars, speed_zones=0)
        net = RoadNetwork(curb)
        mid: list = []
        for o in curb.obstacles:  # onto the centreline of the lane it is parked in
            shift = net.nearest_lane(o.x, o.y, o.yaw)[0].lane_width / 2 - 0.2 - o.width / 2
            moved = replace(o, id=len(mid), x=round(o.x - shift * math.sin(o.yaw), 2),
                            y=round(o.y + shift * math.cos(o.yaw), 2))
            if RoadNetwork(replace(curb, obstacles=(*mid, moved))).is_routable():
                mid.append(moved)
        for name, layout in (("curb", curb), ("midlane", replace(curb, obstacles=tuple(mid)))):
            path = out / f"{name}-{seed}.json"
            path.write_text(json.dumps(v1(layout)))
            files.append((name, seed, path))
    return files


def drive(edge_run: list[str], town: Path, seed: int, routes: int, out: Path) -> list[dict]:
    subprocess.run([*edge_run, "--expert", "--town", str(town), "--town-seed", str(seed), "--routes", str(routes),
                    "--workers", "1", "--no-plots", "--force", "--out", str(out)], check=True,
                   stdout=subprocess.DEVNULL)
    return json.loads((out / "results.json").read_text())["episodes"]


def summarise(episodes: list[dict]) -> dict:
    n = len(episodes)
    ends: dict[str, int] = {}
    for e in episodes:
        ends[e["termination"]] = ends.get(e["termination"], 0) + 1
    return {"episodes": n, "success_rate_pct": round(100.0 * sum(e["success"] for e in episodes) / n, 1),
            "collisions": sum(e.get("collisions_n", len(e.get("collisions") or [])) for e in episodes), "endings": ends}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 towns, 3 routes each")
    ap.add_argument("--towns", type=int, default=5)
    ap.add_argument("--cars", type=int, default=4, help="cars parked per town")
    ap.add_argument("--routes", type=int, default=10, help="routes per town")
    ap.add_argument("--before", help="also drive the towns with this edge-run (an older checkout's)")
    a = ap.parse_args(argv)
    towns, routes = (2, 3) if a.quick else (a.towns, a.routes)
    drivers = {"this": [sys.executable, "-m", "edgebc.simharness.judge.evaluate"]}
    if a.before:
        drivers = {"before": [a.before], **drivers}
    result: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench-parked-") as tmp:
        files = write_towns(Path(tmp), towns, a.cars)
        cars = {name: 0 for name, _, _ in files}
        for name, _, path in files:
            cars[name] += len(json.loads(path.read_text())["obstacles"])
        for who, cmd in drivers.items():
            result[who] = {}
            for suite in ("curb", "midlane"):
                eps = [e for name, seed, path in files if name == suite
                       for e in drive(cmd, path, seed, routes, Path(tmp) / who / path.stem)]
                result[who][suite] = summarise(eps)
                print(who, suite, result[who][suite], flush=True)
    write_result("parked", {
        "quick": a.quick, "towns": towns, "routes_per_town": routes, "cars_per_town": a.cars, "cars_placed": cars,
        "before": a.before, "summary": result,
        "targets": {"expert_success_ge_99": {k: v["success_rate_pct"] >= 99.0 for k, v in result["this"].items()}},
        "note": "success = goal reached without a collision; curb: 4-5 m x 1.75-1.9 m cars 0.2 m off the curb; "
        "midlane: the same cars on the lane's centreline (only those that keep the town routable)",
    })
    return 0


if __name__ == "__main__":
    sys.exit(main())
