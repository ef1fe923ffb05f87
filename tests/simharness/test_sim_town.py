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


@pytest.mark.parametrize("spec,expected", [
    ("lights=0.25,stop=0.25,all_way=0.5", {"lights": 3, "stop": 3, "all_way": 6, "none": 0}),
    ("all", {"lights": 3, "stop": 2, "all_way": 7, "none": 0}),  # 2.4 / 2.4 / 7.2 of 12: the tie goes to lights
    ("lights=0.5", {"lights": 6, "stop": 0, "all_way": 0, "none": 6}),
    ("stop=1", {"lights": 0, "stop": 12, "all_way": 0, "none": 0}),
])
def test_control_mix_gives_the_shares_asked_for(spec, expected):
    town = generate_town(1, "town01", controls=spec)
    assert len(town.junctions) == 12
    lit = {t.junction for t in town.traffic_lights}
    signs: dict[int, int] = {}
    for s in town.stop_signs:
        signs[s.junction] = signs.get(s.junction, 0) + 1
    all_way = {j for j, n in signs.items() if n == town.degree(j)}
    two_way = set(signs) - all_way
    got = {"lights": len(lit), "stop": len(two_way), "all_way": len(all_way),
           "none": len(town.junctions) - len(lit) - len(signs)}
    assert got == expected
    assert not lit & set(signs)
    for j in two_way:  # a two-way stop: the through road goes on, the side road(s) stop
        assert signs[j] == town.degree(j) - 2
    assert town.params["controls"] == generate_town(1, "town01", controls=spec).params["controls"]
    if spec == "stop=1":  # at a four-way junction the east-west road is the major one on a tie
        roads = {r.id: r for r in town.roads}
        four_way = [j.id for j in town.junctions if town.degree(j.id) == 4]
        assert four_way
        for s in (s for s in town.stop_signs if s.junction in four_way):
            dx, dy = roads[s.road].outward(s.junction)
            assert abs(dy) > abs(dx)


def test_a_bad_control_mix_is_one_line():
    with pytest.raises(SimError, match="add up to"):
        generate_town(0, controls="lights=0.8,all_way=0.5")
    with pytest.raises(SimError, match="preset"):
        generate_town(0, controls="lots")
    with pytest.raises(SimError, match="unknown control share"):
        generate_town(0, controls="lights=0.2,stops=0.2")


def test_layout_files_are_strict_about_keys_and_version(tmp_path):
    d = generate_town(0).to_dict()
    assert d["format_version"] == 2 and "version" not in d
    typo = dict(d, stop_sings=d.pop("stop_signs"))
    with pytest.raises(SimError, match="unknown key 'stop_sings' \\(did you mean 'stop_signs'\\?\\)"):
        TownLayout.from_dict(typo)
    d = generate_town(0).to_dict()
    with pytest.raises(SimError, match="format_version 99 is not supported"):
        TownLayout.from_dict(dict(d, format_version=99))
    old = {k: v for k, v in d.items() if k != "format_version"} | {"version": 1}  # written before the rename
    assert TownLayout.from_dict(old) == generate_town(0)
    with pytest.raises(SimError, match="format_version 99"):
        TownLayout.from_dict({k: v for k, v in old.items()} | {"version": 99})


def test_conflicting_greens_at_one_junction_are_refused():
    from edgebc.simharness.world.layout import TrafficLight
    from edgebc.simharness.world.town import t_junction

    base = t_junction()
    west, east, north = 0, 1, 2  # roads of the T: west and east run straight through, north crosses them

    def with_lights(*lights):
        return TownLayout(base.nodes, base.roads, tuple(lights))

    a = dict(green_s=10.0, yellow_s=3.0, red_s=15.0)
    with_lights(TrafficLight(0, 1, west, **a), TrafficLight(1, 1, east, **a))  # opposite approaches: fine
    with_lights(TrafficLight(0, 1, west, **a), TrafficLight(1, 1, north, green_s=10, yellow_s=3, red_s=15,
                                                                  offset_s=14.0))  # north goes while west is red
    with pytest.raises(SimError, match="lights 0 and 1 on crossing approaches to junction 1.*green or yellow"):
        with_lights(TrafficLight(0, 1, west, **a), TrafficLight(1, 1, north, **a))
    with pytest.raises(SimError, match="different cycles"):
        with_lights(TrafficLight(0, 1, west, **a), TrafficLight(1, 1, north, green_s=5, yellow_s=3, red_s=15))
