"""The array-stepped actors move exactly as the scalar reference (``scalar_actors``) on scripted encounters:
a car closing on a slower one, a car at a red light, a car and walkers at a crosswalk, and busy traffic."""
from __future__ import annotations

import numpy as np
from scalar_actors import ScalarTraffic

from edgebc.runtime.actions import Action
from edgebc.simharness.env import DrivingEnv
from edgebc.simharness.world.actors import COARSE_EVERY, COARSE_M, TrafficDensity
from edgebc.simharness.world.town import generate_town, t_junction
from edgebc.simharness.world.vehicles import IDMParams

HAND = TrafficDensity(walkers_per_km=0.01)  # no background actor, but a Traffic to add actors to
SIDE_ROUTE = ((1.75, 15.0), (1.75, 38.0))


def _east_lane(env):
    return next(ln for ln in env.net.lanes if ln.road == 0 and ln.to_node == 1)


def _leader_following(env):
    east = _east_lane(env)
    env.traffic.add_vehicle([east.id], 28.0, 2.0, IDMParams(2.5))
    return [env.traffic.add_vehicle([east.id], 8.0, 8.0, IDMParams(9.0))]


def _red_light(env):
    return [env.traffic.add_vehicle([_east_lane(env).id], 10.0, 8.0, IDMParams(8.0))]


def _crosswalk(env):
    car = env.traffic.add_vehicle([_east_lane(env).id], 28.0, 7.0, IDMParams(7.0))
    on_road = env.traffic.add_pedestrian(np.array([[-9.0, -2.5], [-9.0, 6.0]]), 0.8)
    kerb = env.traffic.add_pedestrian(np.array([[-8.5, -4.2], [-8.5, -3.6], [-8.5, 6.0]]), 1.2, crossings=(1,))
    return [car, on_road, kerb]


def _motion(env):
    tr = env.traffic
    return ([(a.s, a.v, a.hidden, getattr(a, "accel", None)) for a in tr.actors], tr.poses.copy(), dict(tr.claims))


def _run(town, setup, traffic, route, steps, action, scalar):
    with DrivingEnv(town, traffic=traffic) as env:
        env.reset(seed=4, options=route)
        if scalar:
            env.traffic.__class__ = ScalarTraffic
        watched = setup(env) if setup else []
        out = []
        for _ in range(steps):
            env.step(action)
            out.append(_motion(env))
        return out, watched


def _assert_same(town, setup, traffic, route, steps, action=Action.STOP):
    arrays, watched = _run(town, setup, traffic, route, steps, action, scalar=False)
    scalar, _ = _run(town, setup, traffic, route, steps, action, scalar=True)
    for k, ((st_a, pose_a, cl_a), (st_s, pose_s, cl_s)) in enumerate(zip(arrays, scalar)):
        assert st_a == st_s, f"step {k}: actor state differs"
        np.testing.assert_array_equal(pose_a, pose_s, err_msg=f"step {k}: poses differ")
        assert cl_a == cl_s
    return arrays, watched


def test_a_follower_closes_on_a_slower_car_and_settles_behind_it_as_the_reference_does():
    out, (follower,) = _assert_same(t_junction(), _leader_following, HAND, {"route": SIDE_ROUTE}, 60)
    v = [step[0][follower.id][1] for step in out]
    gap = [step[0][0][0] - step[0][follower.id][0] for step in out]
    assert v[-1] < 4.0 < max(v) and min(gap) > 4.5  # it braked for the leader and never touched it


def test_a_car_stops_at_a_red_light_as_the_reference_does():
    town = t_junction("light", light={"green_s": 5.0, "yellow_s": 1.0, "red_s": 20.0, "offset_s": 6.0})
    out, (car,) = _assert_same(town, _red_light, HAND, {"route": SIDE_ROUTE}, 110)
    s, v = out[-1][0][car.id][:2]
    assert v < 0.05 and 30.0 < s < car.path.controls[0][0]  # standing before the stop line


def test_a_car_yields_to_a_crossing_walker_and_a_walker_waits_at_the_kerb_as_the_reference_does():
    out, (car, on_road, kerb) = _assert_same(t_junction(), _crosswalk, HAND, {"route": SIDE_ROUTE}, 90)
    car_v = [step[0][car.id][1] for step in out]
    kerb_v = [step[0][kerb.id][1] for step in out]
    assert min(car_v) < 3.5  # it slowed from 7 m/s for the walker on its lane
    assert 0.0 in kerb_v and kerb_v[-1] > 0.0  # the second walker waited for the gap, then went


def test_busy_traffic_moves_as_the_reference_does():
    out, _ = _assert_same(generate_town(0), None, "busy", {"route_index": 1}, 30, Action.FORWARD)
    assert len(out[0][0]) == 30 and (out[0][1] != out[-1][1]).any()


def test_bodies_are_where_the_actors_are_within_the_coarse_radius_and_never_far_behind_beyond_it():
    with DrivingEnv(generate_town(0), traffic="busy") as env:
        env.reset(seed=2, options={"route_index": 0})
        p, c, lagged = env.world.p, env.world.client, 0
        for _ in range(40):
            info = env.step(Action.FORWARD)[4]
            for a in info["actors"]:
                (bx, by, _), _ = p.getBasePositionAndOrientation(env.traffic.body_of[a["id"]], physicsClientId=c)
                off = float(np.hypot(bx - a["x"], by - a["y"]))
                if np.hypot(a["x"] - info["x"], a["y"] - info["y"]) < COARSE_M - 1.0:
                    assert off < 2e-3, a  # the info rounds to mm
                else:
                    assert off < COARSE_EVERY * 0.1 * 15.0, a  # a few steps of a car's travel at most
                    lagged += off > 2e-3
        assert lagged  # the coarse rate is in force for far actors


def test_the_leader_search_finds_every_leader_the_pair_by_pair_loop_finds_down_to_the_last_bit():
    # random car paths and road users, many of them right at the 2.5-2.6 m reach, against the plain loop over
    # every (car, obstacle) pair: the box pre-filter of ``leader_accel`` must never drop a pair that leads
    from edgebc.simharness.world.kinematics import leader_accel, pad_samples

    rng = np.random.default_rng(3)
    for trial in range(40):
        nc, no = int(rng.integers(1, 8)), int(rng.integers(1, 25))
        parts, rows, idm = [], [], []
        for _ in range(nc):
            k = int(rng.integers(0, 22))  # 0 and 1 samples: a car with no path ahead never follows
            heading = rng.uniform(-np.pi, np.pi) + np.cumsum(rng.normal(0, 0.1, k))
            pts = rng.uniform(-30, 30, 2) + np.cumsum(2.0 * np.stack([np.cos(heading), np.sin(heading)], 1), 0)
            s0 = rng.uniform(0, 50)
            parts.append((pts.reshape(-1, 2), s0 + 2.0 * np.arange(k)))
            rows.append((s0 + rng.uniform(0, 2), rng.uniform(0, 12), 2.25))
            idm.append(IDMParams.draw(rng, rng.uniform(5, 14)).row())
        q, qs, n = pad_samples(parts)
        rows, idm = np.array(rows), np.array(idm)
        obs = np.zeros((no, 6))
        for i in range(no):  # half of them placed 2.3-2.7 m off a random sample of a random car's path
            c = int(rng.integers(nc))
            if n[c] and rng.uniform() < 0.5:
                a = rng.uniform(-np.pi, np.pi)
                obs[i, :2] = q[c, int(rng.integers(n[c]))] + rng.uniform(2.3, 2.7) * np.array([np.cos(a), np.sin(a)])
            else:
                obs[i, :2] = rng.uniform(-40, 40, 2)
            yaw = rng.uniform(-np.pi, np.pi)
            obs[i, 2:] = (rng.uniform(0, 10), np.cos(yaw), np.sin(yaw), rng.uniform(0.35, 2.25))
        lateral = rng.choice([1.3, 1.5, 1.9, 2.6], no)
        skip = rng.uniform(size=(nc, no)) < 0.1
        got = leader_accel(rows, q, qs, n, obs, lateral, skip, idm)
        want = np.full(nc, np.inf)
        for c in range(nc):
            pts, ss = parts[c]
            if len(ss) < 2:
                continue
            for i in range(no):
                if skip[c, i]:
                    continue
                d = [float(np.hypot(obs[i, 0] - x, obs[i, 1] - y)) for x, y in pts]
                j = int(np.argmin(d))
                along = ss[j] - rows[c, 0]
                if d[j] >= 2.5 or d[j] > lateral[i] or along <= 0.3:
                    continue
                ii = min(j + 1, len(ss) - 1)
                tx, ty = pts[ii] - pts[max(ii - 1, 0)]
                v_lead = max(0.0, obs[i, 2] * (obs[i, 3] * tx + obs[i, 4] * ty) / (float(np.hypot(tx, ty)) or 1.0))
                want[c] = min(want[c], IDMParams(*idm[c]).follow(rows[c, 1], along - rows[c, 2] - obs[i, 5], v_lead))
        np.testing.assert_array_equal(got, want, err_msg=f"trial {trial}")
