"""Safety figures on scripted encounters, checked against hand computations: nuPlan-style TTC on its 0.1 s grid,
near misses (one per encounter), pedestrian clearance, hard brakes, comfort and over-speed."""
from __future__ import annotations

import math

import numpy as np
import pytest

from edgebc.simharness.judge import safety_metrics as sm
from edgebc.simharness.judge.scoring import Trace, score_episode

DT = 0.1
FOOT = [1.0, 0.24]


def car(x, y=0.0, vx=0.0, vy=0.0, yaw=math.pi, aid=7, length=4.5, width=1.8):
    return {"id": aid, "kind": "vehicle", "x": x, "y": y, "yaw": yaw, "vx": vx, "vy": vy, "length": length,
            "width": width}


def walker(x, y, vx=0.0, vy=0.0, aid=3):
    return {"id": aid, "kind": "pedestrian", "x": x, "y": y, "yaw": math.atan2(vy, vx) if vx or vy else 0.0,
            "vx": vx, "vy": vy, "length": 0.7, "width": 0.7}


def trace_of(steps, events_at=None, limits=None, yaw=None):
    """steps: one (scooter x, scooter speed, actors) per control step along +x."""
    tr = Trace()
    for i, (x, v, actors) in enumerate(steps):
        tr.record({"t": i * DT, "x": x, "y": 0.0, "yaw": 0.0 if yaw is None else yaw[i], "speed": v,
                   "actors": actors, "footprint_m": FOOT, "events": (events_at or {}).get(i, []),
                   "completion": i / max(len(steps) - 1, 1), "route_length_m": 50.0,
                   **({"speed_limit_kmh": limits[i]} if limits is not None else {})})
    return tr


def head_on(moving_steps, total_steps, gap0=17.25, v=5.0):
    """Scooter (+x, v) and a car (-x, v) closing at 2v from a bumper gap ``gap0``; both stop after
    ``moving_steps`` steps."""
    steps = []
    for i in range(total_steps):
        k = min(i, moving_steps)
        moving = i <= moving_steps
        xs = v * DT * k
        xc = 0.5 + gap0 + 2.25 - v * DT * k
        steps.append((xs, v if moving else 0.0, [car(xc, vx=-v if moving else 0.0)]))
    return steps


def test_head_on_ttc_matches_the_hand_computation_on_nuplans_grid():
    # closing at 10 m/s from 17.25 m: contact after 1.725 s, first 0.1 s grid point inside the overlap: 1.8 s;
    # each step closes 1 m, so step i has TTC (18 - i) x 0.1 s
    tr = trace_of(head_on(moving_steps=12, total_steps=20))
    t, xy = np.array(tr.t), np.stack([tr.x, tr.y], -1)
    ttc = sm.time_to_collision(t, xy, np.array(tr.yaw), np.array(tr.speed), tuple(FOOT),
                               sm.ActorTracks.from_steps(tr.actors))
    assert ttc[:13, 0] == pytest.approx([(18 - i) * 0.1 for i in range(13)])
    assert np.isinf(ttc[13:, 0]).all()  # the scooter stopped: no TTC (nuPlan)


def test_near_miss_is_one_per_encounter_with_its_conflict_point():
    s = score_episode(trace_of(head_on(moving_steps=12, total_steps=20))).safety
    assert s["ttc_min_s"] == pytest.approx(0.6)  # step 12: 5.25 m gap, grid 0.6 s
    assert s["ttc_min_by_actor"] == {"7": pytest.approx(0.6)}
    # TTC < 1.0 s on steps 9..12: four steps, one encounter
    assert s["near_misses_n"] == 1 and s["near_misses_by_class"] == {"pedestrian": 0, "vehicle": 1}
    nm = s["near_misses"][0]
    assert nm["actor"] == 7 and nm["t"] == pytest.approx(1.2) and nm["ttc_s"] == pytest.approx(0.6)
    # scooter at 6 + 0.6 x 5 = 9, car at 14 - 3 = 11: the conflict point is midway
    assert (nm["x"], nm["y"]) == (pytest.approx(10.0), pytest.approx(0.0))


def test_two_encounters_with_one_actor_are_two_near_misses_and_a_hit_is_none():
    first = head_on(moving_steps=12, total_steps=40)
    # 1.5 s later (> the 1 s encounter gap) the same car closes again from the same place
    second = [(x, v, [car(a[0]["x"], vx=a[0]["vx"])]) for x, v, a in head_on(moving_steps=12, total_steps=20)]
    s = score_episode(trace_of(first[:15] + second)).safety
    assert s["near_misses_n"] == 2
    # the same approach ending in contact with that car is a collision, not a near miss
    hit = {14: [{"kind": "collision", "with": "vehicle", "actor": 7, "t": 1.4, "x": 7.0, "y": 0.0, "speed": 5.0}]}
    r = score_episode(trace_of(head_on(moving_steps=14, total_steps=20), events_at=hit))
    assert r.safety["near_misses_n"] == 0 and r.safety["ttc_min_s"] == 0.0  # nuPlan: 0 at an at-fault contact


def test_rotated_box_uses_its_own_extent():
    # the car side-on (yaw 90 deg): 0.9 m of it faces the scooter, so 20 - 0.5 - 0.9 = 18.6 m, 1.86 s -> 1.9 s
    tr = trace_of([(0.0, 5.0, [car(20.0, vx=-5.0, yaw=math.pi / 2)])])
    ttc = sm.time_to_collision(np.zeros(1), np.zeros((1, 2)), np.zeros(1), np.array([5.0]), tuple(FOOT),
                               sm.ActorTracks.from_steps(tr.actors))
    assert ttc[0, 0] == pytest.approx(1.9)


def test_crossing_walker_is_caught_inside_a_short_overlap_window():
    # scooter +x at 4 m/s; a walker 10 m ahead and 3 m to the right crossing at 1.5 m/s. Along x the boxes
    # overlap for t in [2.2875, 2.7125], across for t in [1.6867, 2.3133]: together 26 ms, at grid point 2.3 s
    tr = trace_of([(0.0, 4.0, [walker(10.0, -3.0, vy=1.5)])])
    r = score_episode(tr)
    assert r.safety["ttc_min_s"] == pytest.approx(2.3)
    assert r.safety["near_misses_n"] == 0
    # 10 cm further along, the walker is across (t <= 2.2467 s) before the scooter arrives (2.2875 s)
    tr = trace_of([(0.0, 4.0, [walker(10.0, -2.9, vy=1.5)])])
    assert score_episode(tr).safety["ttc_min_s"] is None


def test_actor_behind_and_stationary_scooter_have_no_ttc():
    behind = trace_of([(0.0, 3.0, [car(-8.0, vx=6.0, yaw=0.0)])])  # a faster car closing from behind
    assert score_episode(behind).safety["ttc_min_s"] is None
    stopped = trace_of([(0.0, 0.0, [car(8.0, vx=-6.0)])])
    assert score_episode(stopped).safety["ttc_min_s"] is None


def test_pedestrian_clearance_is_deck_to_body():
    s = score_episode(trace_of([(0.0, 0.0, [walker(3.0, 1.0)]), (0.0, 0.0, [walker(0.0, 2.0)])])).safety
    # deck half 0.5 x 0.12, body radius 0.35: hypot(2.5, 0.88) - 0.35 and 2 - 0.12 - 0.35
    assert s["pedestrian_clearance_min_m"] == pytest.approx(min(math.hypot(2.5, 0.88) - 0.35, 1.53), abs=1e-3)
    assert score_episode(trace_of([(0.0, 0.0, [car(5.0)])])).safety["pedestrian_clearance_min_m"] is None


def test_hard_brakes_comfort_and_overspeed():
    # 5 m/s, one hard brake at 6 m/s^2 to rest, wait, go at 1 m/s^2, another hard brake
    v = [5.0] * 10 + [max(5.0 - 0.6 * k, 0.0) for k in range(1, 10)] + [0.0] * 10
    v += [0.1 * k for k in range(1, 31)] + [max(3.0 - 0.6 * k, 0.0) for k in range(1, 6)] + [0.0] * 10
    x = np.concatenate([[0.0], np.cumsum(np.array(v[1:]) * DT)])
    limits = [10.0] * 60 + [None] * (len(v) - 60)  # 10 km/h = 2.78 m/s where known
    s = score_episode(trace_of([(float(xi), vi, []) for xi, vi in zip(x, v)], limits=limits)).safety
    assert s["hard_brakes_n"] == 2
    assert s["lon_accel_min_mps2"] == pytest.approx(-6.0, abs=0.05)
    assert not s["comfortable"] and 0 < s["uncomfortable_pct"] < 50
    # above 10 + 1 km/h (3.06 m/s) on the known steps: the first 10 at 5 m/s and the first 3 of the brake
    known_dt = np.diff(np.arange(len(v)) * DT, prepend=0.0)[:60]
    over = [i for i in range(60) if v[i] * 3.6 > 11.0]
    assert s["overspeed_pct"] == pytest.approx(100 * known_dt[over].sum() / known_dt.sum(), abs=1e-3)
    assert s["overspeed_max_kmh"] == pytest.approx(5.0 * 3.6 - 10.0)


def test_gentle_drive_is_comfortable_and_lateral_accel_is_speed_times_yaw_rate():
    n = 40
    yaw = [0.2 * k * DT for k in range(n)]  # 0.2 rad/s at 5 m/s: 1 m/s^2 lateral
    s = score_episode(trace_of([(5.0 * DT * k, 5.0, []) for k in range(n)], yaw=yaw)).safety
    assert s["comfortable"] and s["hard_brakes_n"] == 0 and s["overspeed_pct"] is None
    assert s["lat_accel_max_abs_mps2"] == pytest.approx(1.0, abs=1e-6)
    assert s["ttc_min_s"] is None and s["near_misses_n"] == 0 and s["actors_seen"] == 0


def test_an_actor_touched_is_dropped_from_ttc_afterwards():
    # a walker bumps the scooter at rest (not at fault), then stays 3 m ahead as the scooter moves off
    bump = {2: [{"kind": "collision", "with": "pedestrian", "actor": 3, "t": 0.2, "x": 0.0, "y": 0.0, "speed": 0.0,
                 "at_fault": False}]}
    steps = [(0.0, 0.0, [walker(0.8, 0.0)])] * 3 + [(0.0, 3.0, [walker(3.0, 0.0)])] * 3
    r = score_episode(trace_of(steps, events_at=bump))
    assert r.success and r.safety["ttc_min_s"] is None and r.safety["near_misses_n"] == 0
    # without the contact, the same approach is a TTC of ceil((3 - 0.5 - 0.35) / 3 / 0.1) x 0.1 = 0.8 s
    assert score_episode(trace_of(steps)).safety["ttc_min_s"] == pytest.approx(0.8)
