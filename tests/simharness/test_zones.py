"""Slow zones: layout format 2 (version-1 files still load), one-line errors for bad zone data, the limit in
force reported per step, and the controller holding every driver under it through a zone."""
from __future__ import annotations

import json

import numpy as np
import pytest

from edgebc.runtime.actions import Action
from edgebc.simharness.env import DrivingEnv
from edgebc.simharness.errors import SimError
from edgebc.simharness.world.layout import FORMAT_VERSION, SpeedZone, TownLayout
from edgebc.simharness.world.planner import braking_profile
from edgebc.simharness.world.town import ZONE_LIMIT_KMH, generate_town, t_junction

ROUTE = ((-55.0, -1.75), (40.0, -1.75))
SCHOOL = SpeedZone(0, "school", ((-35.0, -5.5), (-10.0, -5.5), (-10.0, 5.5), (-35.0, 5.5)), 10.0)


def _drive(town, policy, max_steps=600):
    with DrivingEnv(town) as env:
        obs, info = env.reset(options={"route": ROUTE})
        infos = [info]
        for _ in range(max_steps):
            obs, _, term, trunc, info = env.step(policy(env))
            infos.append(info)
            if term or trunc:
                break
    return infos


@pytest.mark.parametrize("driver", ["expert", "always-forward"])
def test_every_driver_stays_under_a_school_zone_limit_through_it(driver):
    policy = (lambda env: env.expert_action()) if driver == "expert" else (lambda env: Action.FORWARD)
    infos = _drive(t_junction(speed_zones=(SCHOOL,)), policy)
    assert infos[-1]["termination"] == "goal"
    inside = [i for i in infos if SCHOOL.contains([[i["x"], i["y"]]])[0]]
    assert len(inside) > 50 and all(i["speed_limit_kmh"] == 10.0 for i in inside)
    assert max(i["speed"] for i in inside) * 3.6 <= 10.0
    assert max(i["speed"] for i in inside) * 3.6 > 9.0  # it does not crawl either
    outside = [i for i in infos if i not in inside]
    assert {i["speed_limit_kmh"] for i in outside} == {30.0}
    assert max(i["speed"] for i in outside if i["x"] > 0) * 3.6 > 19.0  # back to top speed after it


def test_the_controller_slows_ahead_of_a_zone_so_it_enters_at_the_limit():
    s = np.arange(0.0, 60.0)
    limit = np.where((s >= 40) & (s < 50), 6 / 3.6, 30 / 3.6)
    cap = braking_profile(s, limit)
    assert np.all(cap <= limit + 1e-12) and np.all(cap[37:50] <= 6 / 3.6 + 1e-12)
    assert cap[0] == pytest.approx(30 / 3.6) and cap[55] == pytest.approx(30 / 3.6)
    assert np.all(np.diff(cap[20:38]) <= 0)  # a smooth slow-down, not a step at the boundary


def test_version_1_layouts_still_load(tmp_path):
    d = t_junction().to_dict()
    d.pop("speed_zones")
    path = tmp_path / "v1.json"
    path.write_text(json.dumps(d | {"format_version": 1}))
    town = TownLayout.load(path)
    assert town.speed_zones == () and town == t_junction()
    with DrivingEnv(town) as env:
        _, info = env.reset(options={"route": ROUTE})
    assert info["speed_limit_kmh"] == 30.0


def test_zones_round_trip_through_a_version_2_file(tmp_path):
    town = t_junction(speed_zones=(SCHOOL,))
    path = town.save(tmp_path / "town.json")
    assert json.loads(path.read_text())["format_version"] == FORMAT_VERSION == 2
    assert TownLayout.load(path) == town and TownLayout.load(path).speed_zones == (SCHOOL,)


@pytest.mark.parametrize(
    "zone, message",
    [
        ({"kind": "park"}, "kind 'park' is not one of shared, school"),
        ({"limit_kmh": 0}, "limit 0.0 km/h is outside 1..200"),
        ({"polygon": [[0, 0], [1, 1]]}, "polygon needs at least three"),
        ({"polygon": [[0, 0], [10, 0], [20, 0]]}, "polygon encloses 0 m\\^2"),
        ({"polygon": "square"}, "polygon must be a list of \\[x, y\\] points"),
        ({"speed": 5}, "unknown speed zone key"),
    ],
)
def test_bad_zone_data_is_a_one_line_error(tmp_path, zone, message):
    d = t_junction(speed_zones=(SCHOOL,)).to_dict()
    d["speed_zones"][0].update(zone)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(SimError, match=message) as e:
        TownLayout.load(path)
    assert str(path) in str(e.value) and "\n" not in str(e.value)


def test_generated_towns_get_a_school_street_and_a_shared_area_from_their_own_stream():
    town = generate_town(1000)
    assert [(z.kind, z.limit_kmh) for z in town.speed_zones] == [("school", ZONE_LIMIT_KMH["school"]),
                                                                  ("shared", ZONE_LIMIT_KMH["shared"])]
    plain = generate_town(1000, speed_zones=0)
    assert plain.speed_zones == () and plain.obstacles == town.obstacles and plain.roads == town.roads
    assert generate_town(1000) == town  # reproducible


def test_the_scored_episode_through_a_zone_shows_no_over_speed():
    from edgebc.simharness.judge.scoring import Trace, score_episode

    town = t_junction(speed_zones=(SpeedZone(0, "shared", SCHOOL.polygon, 6.0),))
    trace = Trace()
    for info in _drive(town, lambda env: env.expert_action()):
        trace.record(info, info["applied_action"])
    result = score_episode(trace, "zone")
    assert result.success and 6.0 in trace.speed_limit_kmh
    assert result.safety["overspeed_pct"] == 0.0 and result.safety["overspeed_max_kmh"] == 0.0
