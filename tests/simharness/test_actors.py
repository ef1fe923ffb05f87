"""Moving actors: cars follow lanes and stop for red lights, walkers keep to sidewalks and crosswalks, contacts
with the scooter are collisions by class with fault and speed, density 0 leaves the world as it was."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scalar_actors import in_the_way

from edgebc.runtime.actions import Action
from edgebc.simharness.env import DrivingEnv
from edgebc.simharness.errors import SimError
from edgebc.simharness.world.actors import TrafficDensity
from edgebc.simharness.world.layout import TownLayout
from edgebc.simharness.world.town import generate_town, t_junction
from edgebc.simharness.world.vehicles import IDMParams
from edgebc.simharness.world.walkers import IN_THE_WAY_AHEAD_M, STEP_ROUND_AFTER_S, STEP_ROUND_CLEAR_M, Pedestrian

#: A density that rounds to no background actor but gives the episode a Traffic to add actors to by hand.
HAND = TrafficDensity(walkers_per_km=0.01)
SIDE_ROUTE = ((1.75, 15.0), (1.75, 38.0))  # on the side road, clear of the main road


def _steps(env, n, action=Action.STOP):
    infos = []
    for _ in range(n):
        infos.append(env.step(action)[4])
    return infos


def test_a_car_follows_its_lane_and_waits_at_a_red_light_then_goes_on_green():
    town = t_junction("light", light={"green_s": 5.0, "yellow_s": 1.0, "red_s": 20.0, "offset_s": 6.0})  # red 0..20 s
    with DrivingEnv(town, traffic=HAND) as env:
        env.reset(seed=0, options={"route": SIDE_ROUTE})
        east = next(ln for ln in env.net.lanes if ln.road == 0 and ln.to_node == 1)
        car = env.traffic.add_vehicle([east.id], 10.0, 8.0, IDMParams(8.0))
        infos = _steps(env, 150)  # 15 s of red
        me = [a for a in infos[-1]["actors"] if a["id"] == car.id][0]
        line_x = east.points[-1][0]
        assert abs(me["y"] - east.points[-1][1]) < 0.05  # on its lane
        assert line_x - 3.0 < me["x"] + car.length / 2 <= line_x + 0.3 and abs(me["vx"]) < 0.05
        infos = _steps(env, 120)  # green from 20 s: through the junction and away
        xs = [a["x"] for i in infos for a in i["actors"] if a["id"] == car.id]
        assert max(xs) > 5.0 or car.hidden or car.s > east.length + 5


def test_background_walkers_stay_on_sidewalks_except_at_crosswalks():
    town = generate_town(0)
    with DrivingEnv(town, traffic="walkers=16,cars=0") as env:
        env.reset(seed=3, options={"route_index": 0})
        walkers0 = {a["id"]: (a["x"], a["y"]) for a in env._info([])["actors"]}
        assert len(walkers0) == round(16 * 1.2666)
        cw = np.array([[c.x, c.y] for c in town.crosswalks])
        infos = _steps(env, 120)
        for info in infos[::5]:
            for a in info["actors"]:
                if _on_carriageway(town, a):
                    assert np.hypot(*(cw - (a["x"], a["y"])).T).min() < 2.5, a
        moved = [math.dist(walkers0[a["id"]], (a["x"], a["y"])) for a in infos[-1]["actors"]]
        assert np.median(moved) > 5.0  # 12 s at 1.0-1.6 m/s, waits at kerbs aside


def _on_carriageway(town, a) -> bool:
    from edgebc.simharness.world.roads import point_polyline

    p = np.array([a["x"], a["y"]])
    return any(point_polyline(p, np.asarray(r.points))[0] < r.width / 2 - 0.1 for r in town.roads)


def _walker_across(env, x, y0, y1, speed):
    return env.traffic.add_pedestrian(np.array([[x, y0], [x, y1]]), speed)


def test_driving_into_a_crossing_walker_is_an_at_fault_pedestrian_collision():
    with DrivingEnv(t_junction(), traffic=HAND) as env:
        env.reset(seed=0, options={"route": ((-55.0, -1.75), (40.0, -1.75))})
        walker = _walker_across(env, -40.0, -1.95, -1.55, 0.05)  # standing in the lane, barely moving
        infos = _steps(env, 80, Action.FORWARD)
        hits = [e for i in infos for e in i["events"] if e["kind"] == "collision"]
        assert hits and hits[0]["with"] == "pedestrian" and hits[0]["actor"] == walker.id
        assert hits[0]["at_fault"] and hits[0]["speed"] > 2.0
        assert "rear" not in hits[0] and infos[0]["footprint_m"] == [1.0, 0.24] and infos[0]["scenario"] is None


def test_a_walker_hitting_a_stationary_scooter_is_not_its_fault():
    with DrivingEnv(t_junction(), traffic=HAND) as env:
        env.reset(seed=0, options={"route": ((-40.0, -1.75), (40.0, -1.75))})
        walker = _walker_across(env, -40.0, -6.0, 3.0, 1.5)
        infos = _steps(env, 60)
        hits = [e for i in infos for e in i["events"] if e["kind"] == "collision"]
        assert hits and hits[0]["with"] == "pedestrian" and hits[0]["actor"] == walker.id
        assert not hits[0]["at_fault"] and hits[0]["speed"] < 0.1


def test_the_expert_stops_for_a_walker_in_its_lane_and_the_image_shows_the_stop():
    from edgebc.simharness.drivers.expert import label_from_image

    with DrivingEnv(t_junction(), traffic=HAND) as env:
        obs, info = env.reset(seed=0, options={"route": ((-55.0, -1.75), (40.0, -1.75))})
        _walker_across(env, -30.0, -6.0, 3.0, 0.3)
        for _ in range(200):
            obs, _, term, trunc, info = env.step(info["expert_action"])
            assert label_from_image(obs, env.renderer) == info["expert_action"]
            assert not [e for e in info["events"] if e["kind"] == "collision"]
            if info["stop"] == "actor":
                assert info["expert_action"] == Action.STOP and (obs == 128).any()
            if term or trunc:
                break
        assert info["termination"] == "goal"


def test_density_zero_is_the_world_without_actors():
    town = generate_town(1)

    def run(**kw):
        with DrivingEnv(town, **kw) as env:
            obs, info = env.reset(seed=5, options={"route_index": 1})
            out = []
            for _ in range(150):
                obs, _, term, trunc, info = env.step(info["expert_action"])
                out.append((info["x"], info["y"], info["speed"], info["expert_action"]))
            return out, env.traffic

    plain, tr0 = run()
    zero, tr1 = run(traffic="none")
    assert plain == zero and tr0 is None and tr1 is None


def test_same_seed_same_actor_motion():
    town = generate_town(2)

    def run():
        with DrivingEnv(town, traffic="busy") as env:
            obs, info = env.reset(seed=11, options={"route_index": 0})
            return [info["actors"] for info in (env.step(info["expert_action"])[4] for _ in range(60))]

    a, b = run(), run()
    assert a == b and len(a[0]) > 20
    assert a[0] != a[-1]  # and they do move


def test_version_1_layouts_load_without_crosswalks():
    d = generate_town(0).to_dict()
    d1 = {k: v for k, v in d.items() if k != "crosswalks"} | {"format_version": 1}
    old = TownLayout.from_dict(d1)
    assert old.crosswalks == () and old.roads == generate_town(0).roads
    assert len(TownLayout.from_dict(d).crosswalks) == len(generate_town(0).crosswalks) > 0


@pytest.mark.parametrize("bad", ["lots", "walkers=-1", "cars=x", "-5", "walkers=1,bikes=2"])
def test_bad_densities_are_one_line_errors(bad):
    with pytest.raises(SimError) as e:
        TrafficDensity.parse(bad)
    assert "\n" not in str(e.value)


def test_bad_scenario_names_are_one_line_errors():
    with pytest.raises(SimError, match="unknown scenario 'jaywalk'.*did you mean 'jaywalker'") as e:
        DrivingEnv(t_junction(), scenario="jaywalk")
    assert "\n" not in str(e.value)


def test_the_optional_actor_layer_draws_footprints_under_the_path_and_keeps_labels():
    from edgebc.runtime.imagespec import ACTOR_VALUE, ImageSpec
    from edgebc.simharness.drivers.expert import label_from_image

    spec = ImageSpec(64, 64, "bev", actors=True)
    assert ImageSpec.from_dict(spec.to_dict()) == spec and "actors" not in ImageSpec().to_dict()
    with DrivingEnv(t_junction(), traffic=HAND, image_spec=spec) as env:
        obs, info = env.reset(seed=0, options={"route": ((-55.0, -1.75), (40.0, -1.75))})
        _walker_across(env, -45.0, -1.75, -1.7, 0.01)  # 8 m ahead, in the lane
        seen = False
        for _ in range(30):
            obs, _, _, _, info = env.step(info["expert_action"])
            seen |= bool((obs == ACTOR_VALUE).any())
            assert label_from_image(obs, env.renderer) == info["expert_action"]
        assert seen and info["expert_action"] == Action.STOP
    with DrivingEnv(t_junction(), traffic=HAND) as env:  # off by default: no actor pixels
        obs, info = env.reset(seed=0, options={"route": ((-55.0, -1.75), (40.0, -1.75))})
        _walker_across(env, -45.0, -1.75, -1.7, 0.01)
        assert not (env.step(Action.STOP)[0] == ACTOR_VALUE).any()


def test_a_car_that_leaves_the_world_frees_the_junction_it_held():
    # Held-out town 1000, route 0 with crossing traffic: the scenario car leaves the world (end of its path)
    # while holding a junction; a background car then waited at that junction for good and the scooter,
    # stopped behind it, timed out.
    from edgebc.simharness.judge.evaluate import RunConfig, env_kwargs, make_env
    from edgebc.simharness.judge.suite import default_suite

    case = default_suite(1, scenarios="crossing_traffic", traffic="light").cases[0]
    env = make_env(case, **env_kwargs(RunConfig(expert=True, plots=False)))
    try:
        _, info = env.reset(seed=case.seed, options=case.reset_options())
        while True:
            _, _, term, trunc, info = env.step(info["expert_action"])
            held = env.traffic.claims
            assert all(not a.hidden for a in env.traffic.actors if a.kind == "vehicle" and a.id in held.values())
            if term or trunc:
                break
        assert info["termination"] == "goal"
    finally:
        env.close()


def test_a_walker_running_into_the_back_of_a_moving_scooter_is_not_its_fault():
    # nuPlan's rear collision: the scooter moves (here braking from a walking pace), the walker catches it up.
    with DrivingEnv(t_junction(), traffic=HAND) as env:
        env.reset(seed=0, options={"route": ((-40.0, -1.75), (40.0, -1.75))})
        walker = env.traffic.add_pedestrian(np.array([[-42.6, -1.75], [-30.0, -1.75]]), 2.5)
        infos = _steps(env, 4, Action.FORWARD) + _steps(env, 40, Action.STOP)
        hits = [e for i in infos for e in i["events"] if e["kind"] == "collision"]
        assert hits and hits[0]["actor"] == walker.id and hits[0]["speed"] >= 0.1
        assert hits[0]["rear"] and not hits[0]["at_fault"]


def _walk_towards_standing_scooter(scooter_xy, steps=150, dt=0.1):
    """A background walker (a path long enough never to grow, so no sidewalk network is needed) walking +x along
    y = 0 at 1.2 m/s towards a scooter standing at ``scooter_xy``: (its speed each step, its position each step)."""
    walker = Pedestrian(0, [[0.0, 0.0], [60.0, 0.0]], 1.2, sidewalks=object())
    speeds, where = [], []
    for k in range(steps):
        assert walker.ready(k * dt)
        walker.choose_speed(dt, np.zeros((0, 4)), in_the_way(walker.pose(), scooter_xy), scooter_xy)
        walker.s = min(walker.s + walker.v * dt, walker.end)
        speeds.append(walker.v)
        where.append(walker.pose()[:2])
    return np.array(speeds), np.array(where)


@pytest.mark.parametrize("lateral", [0.64, -0.3, 0.0])
def test_a_walker_kept_waiting_by_the_standing_scooter_steps_round_it_and_walks_on(lateral):
    """Traced in a busy episode that timed out at 442 s: three walkers 1-2 m ahead of the standing scooter, 0.64 m
    off its heading, waited for it while it waited for them. A walker waits STEP_ROUND_AFTER_S, then passes it."""
    scooter = (6.0, lateral)
    speeds, where = _walk_towards_standing_scooter(scooter)
    stood = np.flatnonzero(speeds == 0.0)
    assert len(stood) and abs(len(stood) * 0.1 - STEP_ROUND_AFTER_S) < 0.15  # one wait, as long as its patience
    assert np.all(np.diff(stood) == 1)
    first = where[stood[0]]
    assert 0.0 < scooter[0] - first[0] < IN_THE_WAY_AHEAD_M  # it stopped where it stood in the way
    gaps = np.hypot(*(where[stood[-1]:] - scooter).T)
    assert gaps.min() >= min(gaps[0], STEP_ROUND_CLEAR_M) - 0.05  # it does not close on the scooter going round
    on_far_side = np.sign(where[stood[-1]:, 1][np.argmin(np.abs(where[stood[-1]:, 0] - scooter[0]))])
    assert on_far_side == (-1.0 if lateral > 0 else 1.0)  # round the side of its line away from the scooter
    assert where[-1][0] > scooter[0] + STEP_ROUND_CLEAR_M and abs(where[-1][1]) < 1e-6  # past it, back on its path


def test_a_walker_is_not_held_by_a_scooter_beside_its_way_nor_a_scenario_walker_by_one_in_it():
    speeds, _ = _walk_towards_standing_scooter((6.0, 1.5), steps=60)
    assert np.all(speeds == 1.2)
    scripted = Pedestrian(0, [[0.0, 0.0], [60.0, 0.0]], 1.2)  # a scenario's walker never reacts
    for k in range(60):
        scripted.choose_speed(0.1, np.zeros((0, 4)), in_the_way(scripted.pose(), (6.0, 0.0)), (6.0, 0.0))
        assert scripted.v == 1.2
        scripted.s += scripted.v * 0.1


def test_a_walker_stepping_round_the_scooter_still_waits_for_a_gap_at_a_kerb_on_the_way():
    def drive(cars):
        # a kerb at x = 7, a crosswalk across a road 6 m wide (its middle at x = 10), then the far sidewalk
        walker = Pedestrian(0, [[0.0, 0.0], [7.0, 0.0], [10.0, 0.0], [13.0, 0.0], [60.0, 0.0]], 1.2,
                            sidewalks=object(), crossings=(1,))
        xs = []
        for k in range(200):
            walker.choose_speed(0.1, cars, in_the_way(walker.pose(), (6.0, 0.0)), (6.0, 0.0))
            walker.s = min(walker.s + walker.v * 0.1, walker.end)
            xs.append(walker.pose()[0])
        return walker, np.array(xs)

    free, xs_free = drive(np.zeros((0, 4)))  # (the scooter is left out of the movers: its gap is not the test)
    assert free.round_until > 0 and xs_free[-1] > 12.0  # stepped round, on its way
    car = np.array([[10.0, -3.0, 0.0, 0.0]])  # a car standing on the crosswalk's road: no gap
    held, xs_held = drive(car)
    assert held.round_until > 0 and 5.0 < xs_held[-1] < 8.0  # stepped round, then waits at the kerb in the detour
