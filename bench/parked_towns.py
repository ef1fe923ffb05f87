"""Write the parked-car towns the expert is measured on: generated towns (seeds 1000 up, small scale) with
4-5 m cars parked at the curb (``curb-SEED.json``) and the same cars moved onto the lane's centreline
(``midlane-SEED.json``, where they fill the lane; only those that keep the town routable), as version-1
layouts without slow zones, so that code from before slow zones and passing lines reads the same towns.

    python -m bench.parked_towns OUT_DIR [--towns 5] [--cars 4]
    edge-run --expert --town OUT_DIR/curb-1000.json --routes 10 --out ...
"""
from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path

from edgebc.simharness.world.roads import RoadNetwork
from edgebc.simharness.world.town import HELD_OUT_TOWN_SEEDS_FROM, generate_town


def _v1(layout) -> dict:
    d = layout.to_dict()
    d.pop("speed_zones")
    return d | {"format_version": 1}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--towns", type=int, default=5)
    ap.add_argument("--cars", type=int, default=4)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for seed in range(HELD_OUT_TOWN_SEEDS_FROM, HELD_OUT_TOWN_SEEDS_FROM + args.towns):
        curb = generate_town(seed, obstacles=args.cars, speed_zones=0)
        net = RoadNetwork(curb)
        mid = []
        for o in curb.obstacles:  # onto the centreline of the lane it is parked in
            lane = net.nearest_lane(o.x, o.y, o.yaw)[0]
            shift = lane.lane_width / 2 - 0.2 - o.width / 2
            moved = replace(o, id=len(mid), x=round(o.x - shift * math.sin(o.yaw), 2),
                            y=round(o.y + shift * math.cos(o.yaw), 2))
            if RoadNetwork(replace(curb, obstacles=(*mid, moved))).is_routable():
                mid.append(moved)
        midlane = replace(curb, obstacles=tuple(mid))
        (args.out / f"curb-{seed}.json").write_text(json.dumps(_v1(curb)))
        (args.out / f"midlane-{seed}.json").write_text(json.dumps(_v1(midlane)))
        print(seed, "cars", [(o.length, o.width) for o in curb.obstacles], "mid-lane", len(mid))


if __name__ == "__main__":
    main()
