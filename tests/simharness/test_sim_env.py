"""DrivingEnv: the expert completes routes, runs are reproducible, collisions and infractions are reported."""
from __future__ import annotations

import gymnasium as gym
import pytest

from edgebc.runtime.actions import Action
from edgebc.simharness.env import DrivingEnv
from edgebc.simharness.errors import SimError
from edgebc.simharness.world.town import generate_town, t_junction

ROUTE = ((-50.0, -1.75), (40.0, -1.75))


def _run(env, policy=None, max_steps=3000, **reset):
    obs, info = env.reset(**reset)
    infos = [info]
    for _ in range(max_steps):
        a = info["expert_action"] if policy is None else policy(info)
        obs, _, term, trunc, info = env.step(a)
        infos.append(info)
        if term or trunc:
            break
    return infos


@pytest.fixture(scope="module")
def town_env():
    env = DrivingEnv(generate_town(0, "small"))
    yield env
    env.close()


def test_env_speaks_gymnasium(town_env):
    obs, info = town_env.reset(seed=1)
    assert isinstance(town_env, gym.Env)
    assert town_env.observation_space.contains(obs)
    assert town_env.action_space.n == 4
    for key in ("t", "x", "y", "yaw", "speed", "progress_m", "route_length_m", "completion", "lateral_dev_m",
                "off_road", "expert_action", "events", "termination"):
        assert key in info
    assert town_env.route.waypoints.shape[1] == 2 and town_env.route.length_m >= 40
    with pytest.raises(SimError):
        town_env.step(7)


def test_env_passes_the_gymnasium_checker():
    from gymnasium.utils.env_checker import check_env

    with DrivingEnv(t_junction()) as env:
        check_env(env, skip_render_check=True)


def test_off_road_comes_from_the_road_geometry():
    with DrivingEnv(t_junction()) as env:
        net = env.net
        assert net.on_road(-30.0, -1.75) and net.on_road(-30.0, 1.75)  # both lanes
        assert net.on_road(0.0, 0.0)  # the junction
        assert not net.on_road(-30.0, 5.0)  # the sidewalk
        assert not net.on_road(-30.0, 20.0)


def test_expert_completes_routes_in_a_small_town_without_infractions(town_env):
    for k in range(4):
        infos = _run(town_env, options={"route_index": k})
        last = infos[-1]
        assert last["termination"] == "goal", (k, last)
        assert last["completion"] > 0.95
        assert not [e for i in infos for e in i["events"]], k
        assert not any(i["off_road"] for i in infos), k


def test_same_town_route_and_actions_give_identical_infos():
    def trace(env):
        infos = _run(env, max_steps=150, options={"route_index": 5})
        return [(i["x"], i["y"], i["yaw"], i["speed"], i["expert_action"]) for i in infos]

    with DrivingEnv(town_seed=2) as a, DrivingEnv(town_seed=2) as b:
        first = trace(a)
        assert trace(b) == first
        assert trace(a) == first  # and again after a reset of the same env


def test_driving_into_a_wall_registers_a_building_collision():
    with DrivingEnv(t_junction(walls=((-20.0, -1.75, 2.0, 6.0),))) as env:
        infos = _run(env, policy=lambda i: Action.FORWARD, max_steps=200, options={"route": ROUTE})
    hits = [e for i in infos for e in i["events"] if e["kind"] == "collision"]
    assert hits and hits[0]["with"] == "building"
    assert hits[0]["x"] < -20.0
    assert len(hits) == 1  # one event per contact, not one per step
    assert infos[-1]["termination"] == "blocked"


def test_stop_sign_expert_stops_and_goes_a_rolling_scooter_is_flagged():
    with DrivingEnv(t_junction("stop_sign")) as env:
        infos = _run(env, options={"route": ROUTE})
        assert infos[-1]["termination"] == "goal"
        assert not [e for i in infos for e in i["events"]]
        assert min(i["speed"] for i in infos[20:]) < 0.1
        rolling = _run(env, policy=lambda i: Action.FORWARD, options={"route": ROUTE})
    assert [e["kind"] for i in rolling for e in i["events"]] == ["stop_sign"]


def test_running_a_red_light_is_an_infraction():
    always_red = {"green_s": 1.0, "yellow_s": 0.0, "red_s": 1000.0, "offset_s": 1.0}
    with DrivingEnv(t_junction("light", light=always_red)) as env:
        infos = _run(env, policy=lambda i: Action.FORWARD, options={"route": ROUTE})
        assert [e["kind"] for i in infos for e in i["events"]] == ["red_light"]
        waiting = _run(env, max_steps=200, options={"route": ROUTE})
    assert waiting[-1]["termination"] is None  # waiting at a red light is not "blocked"
    assert waiting[-1]["expert_action"] == Action.STOP


@pytest.mark.parametrize("latency_s, start_x", [(0.1, -15.5), (0.1, -12.0), (0.1, -10.0), (0.2, -30.0), (0.2, -12.0)])
def test_with_action_latency_the_expert_still_halts_before_a_stop_sign_line(latency_s, start_x):
    """A stop must become active earlier by what the scooter covers before the command lands: planned as if
    the brake came on at once, the expert ran these signs at one and two control periods of latency, while
    the jerk-limited brake was still ramping out the acceleration in force."""
    with DrivingEnv(t_junction("stop_sign"), action_latency_s=latency_s) as env:
        infos = _run(env, options={"route": ((start_x, -1.75), (40.0, -1.75))})
    assert infos[-1]["termination"] == "goal"
    assert [e["kind"] for i in infos for e in i["events"]] == []
    assert min(i["speed"] for i in infos[20:]) < 0.1  # it did stop


def test_action_latency_holds_the_previous_action():
    with DrivingEnv(t_junction(), action_latency_s=0.25) as env:
        env.reset(options={"route": ROUTE})
        applied = [env.step(Action.STOP)[4]["applied_action"] for _ in range(4)]
    assert applied == [Action.FORWARD, Action.FORWARD, Action.STOP, Action.STOP]


def test_a_route_through_an_obstacle_that_fills_its_lane_is_refused():
    from edgebc.simharness.world.layout import Obstacle

    with DrivingEnv(t_junction(obstacles=(Obstacle(0, -20.0, -1.75),))) as env:  # mid-lane: no room beside it
        with pytest.raises(SimError, match=r"passes through obstacle 0 at \(-20, -1.75\)"):
            env.reset(options={"route": ((-50.0, -1.75), (-10.0, -1.75))})
