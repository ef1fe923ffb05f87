"""Towns: generated towns are connected and reproducible, layouts round-trip and bad ones are refused."""
from __future__ import annotations

import json

import numpy as np
import pytest

from edgebc.simharness.errors import SimError
from edgebc.simharness.world.layout import TownLayout
from edgebc.simharness.world.planner import plan_route
from edgebc.simharness.world.roads import RoadNetwork
from edgebc.simharness.world.town import generate_town


@pytest.mark.parametrize("scale,seeds", [("small", range(6)), ("town01", range(2))])
def test_every_generated_town_is_connected(scale, seeds):
    for seed in seeds:
        town = generate_town(seed, scale)
        net = RoadNetwork(town)
        assert net.is_strongly_connected(), (scale, seed)
        assert net.is_routable(), (scale, seed)  # also with the obstacle-blocked lanes left out
        # any two points route: corners of the town to each other
        x0, y0, x1, y1 = town.bounds
        for a, b in [((x0, y0), (x1, y1)), ((x1, y1), (x0, y0)), ((x0, y1), (x1, y0))]:
            r = plan_route(net, a, b)
            assert r.length_m > 0.5 * np.hypot(x1 - x0, y1 - y0)


def test_town_scales_have_the_sizes_asked_for():
    small, big = generate_town(0, "small"), generate_town(0, "town01")
    x0, y0, x1, y1 = small.bounds
    assert (x1 - x0, y1 - y0) == pytest.approx((200, 200), abs=1)
    x0, y0, x1, y1 = big.bounds
    assert (x1 - x0, y1 - y0) == pytest.approx((450, 385), abs=1)
    assert 10 <= len(big.junctions) <= 13
    assert big.traffic_lights and big.buildings


def test_same_seed_same_town_and_other_seed_other_town():
    assert generate_town(3).to_dict() == generate_town(3).to_dict()
    assert generate_town(3).to_dict() != generate_town(4).to_dict()


def test_layout_round_trips_through_json(tmp_path):
    town = generate_town(1, obstacles=2)
    path = town.save(tmp_path / "town.json")
    again = TownLayout.load(path)
    assert again == town
    assert again.params["seed"] == 1
    assert len(again.obstacles) == 2


def test_route_waypoints_are_one_to_two_metres_apart_and_avoid_obstacles():
    town = generate_town(2, obstacles=2)
    net = RoadNetwork(town)
    x0, y0, x1, y1 = town.bounds
    r = plan_route(net, (x0, y0), (x1, y1))
    gaps = np.hypot(*np.diff(r.waypoints, axis=0).T)
    assert gaps.min() >= 0.5 and gaps.max() <= 2.0
    assert not any(net.segments[s].blocked for s in r.segments[1:-1])
    assert not [s for s in r.stops if s.kind == "obstacle"]


def test_bad_layouts_are_refused_with_a_message(tmp_path):
    d = generate_town(0).to_dict()
    d["roads"][0]["end"] = 999
    with pytest.raises(SimError, match="unknown node 999"):
        TownLayout.from_dict(d)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(SimError, match="bad.json"):
        TownLayout.load(bad)
    with pytest.raises(SimError, match="not found"):
        TownLayout.load(tmp_path / "missing.json")
    bad.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(SimError, match="not an edgebc town layout"):
        TownLayout.load(bad)


def test_a_hand_written_layout_with_a_curved_street_drives(tmp_path):
    from edgebc.simharness.env import DrivingEnv

    arc = [(30 + 30 * np.cos(t), 30 * np.sin(t)) for t in np.linspace(0, np.pi, 25)]
    d = {"format": "edgebc.town", "nodes": [{"id": 0, "x": 0, "y": 0}, {"id": 1, "x": 60, "y": 0}],
         "roads": [{"id": 0, "start": 0, "end": 1, "points": [[0, 0], [60, 0]], "width": 7.0},
                   {"id": 1, "start": 1, "end": 0, "points": arc, "width": 7.0, "speed_limit_kmh": 12}]}
    (tmp_path / "loop.json").write_text(json.dumps(d))
    with DrivingEnv(str(tmp_path / "loop.json")) as env:
        obs, info = env.reset(options={"route": ((20.0, -1.75), (30.0, 31.75))})
        speeds = []
        while True:
            obs, _, term, trunc, info = env.step(info["expert_action"])
            speeds.append((info["speed"], info["y"]))
            assert not info["events"] and not info["off_road"]
            if term or trunc:
                break
    assert info["termination"] == "goal"
    on_arc = [v for v, y in speeds if y > 15]  # well into the curved street, limited to 12 km/h
    assert on_arc and max(on_arc) <= 12 / 3.6 + 0.05
