"""Scoring maths on hand-made traces: dedup, per-event multiplication, off-road, success, aggregates."""
from __future__ import annotations

import pytest

from edgebc.simharness.judge.scoring import (
    PENALTY,
    Trace,
    aggregate,
    dedup_collisions,
    infraction_penalty,
    score_episode,
)


def coll(t, x, y=0.0, what="building"):
    return {"kind": "collision", "with": what, "t": t, "x": x, "y": y}


def straight_trace(n=11, step_m=1.0, dt=0.1, events_at=None, off_road=None, completion=1.0, termination="goal"):
    """A drive along +x, one metre per step; ``events_at`` maps step -> events."""
    tr = Trace()
    for i in range(n):
        tr.record({"t": i * dt, "x": i * step_m, "y": 0.0, "speed": step_m / dt, "lateral_dev_m": 0.1 * (i % 3),
                   "off_road": bool(off_road and i in off_road), "events": (events_at or {}).get(i, []),
                   "completion": completion * i / (n - 1), "route_length_m": (n - 1) * step_m,
                   "termination": termination if i == n - 1 else None})
    return tr


def test_repeated_contacts_with_the_same_wall_count_once():
    events = [coll(1.0, 10.0), coll(1.1, 10.2), coll(3.0, 12.0), coll(5.9, 14.0)]
    assert len(dedup_collisions(events)) == 1


def test_collisions_far_apart_in_space_or_time_count_separately():
    events = [coll(1.0, 0.0), coll(2.0, 8.0), coll(20.0, 8.5)]
    kept = dedup_collisions(events)
    assert [e["t"] for e in kept] == [1.0, 2.0, 20.0]


def test_different_object_types_are_not_merged():
    events = [coll(1.0, 0.0, what="building"), coll(1.1, 0.1, what="pedestrian")]
    assert len(dedup_collisions(events)) == 2


def test_penalties_multiply_per_event():
    cols = [coll(0, 0, what="pedestrian"), coll(10, 50, what="vehicle"), coll(20, 100, what="obstacle")]
    p = infraction_penalty(cols, red_lights=2, stop_signs=1, offroad_fraction=0.0)
    assert p == pytest.approx(0.50 * 0.60 * 0.65 * 0.70 * 0.70 * 0.80)
    assert infraction_penalty([], 0, 0, 0.25) == pytest.approx(0.75)


def test_clean_drive_scores_full_marks():
    r = score_episode(straight_trace(), "ep")
    assert r.success and r.termination == "goal"
    assert r.completion_pct == pytest.approx(100.0)
    assert r.driving_score == pytest.approx(100.0)
    assert r.distance_m == pytest.approx(10.0) and r.time_s == pytest.approx(1.0)
    assert r.mean_speed_mps == pytest.approx(10.0)
    assert r.lateral_dev_max_m == pytest.approx(0.2)


def test_off_road_share_is_by_distance_and_scales_the_score():
    r = score_episode(straight_trace(off_road={3, 4}))  # 2 of the 10 driven metres off the road
    assert r.offroad_pct == pytest.approx(20.0)
    assert r.driving_score == pytest.approx(80.0)


def test_a_collision_costs_success_and_its_penalty():
    r = score_episode(straight_trace(events_at={5: [coll(0.5, 5.0)], 6: [coll(0.6, 6.0)]}))
    assert not r.success
    assert len(r.collisions) == 1
    assert r.driving_score == pytest.approx(100.0 * PENALTY["static"])


def test_red_light_lowers_the_score_but_is_not_a_failure():
    r = score_episode(straight_trace(events_at={4: [{"kind": "red_light", "t": 0.4, "x": 4.0, "y": 0.0}]}))
    assert r.success and r.red_lights == 1
    assert r.driving_score == pytest.approx(70.0)


def test_reaching_the_goal_completes_the_route():
    r = score_episode(straight_trace(completion=0.95))  # the env stops within a few metres of the goal
    assert r.success and r.completion_pct == pytest.approx(100.0)
    r = score_episode(straight_trace(completion=0.95, termination="timeout"))
    assert not r.success and r.completion_pct == pytest.approx(95.0)


def test_blocked_episode_is_not_a_success():
    r = score_episode(straight_trace(step_m=0.0, completion=0.02, termination="blocked"))
    assert not r.success and r.termination == "blocked"
    assert r.completion_pct < 5 and r.distance_m == 0


def test_aggregate_per_km_and_rates():
    a = score_episode(straight_trace(n=501, events_at={100: [coll(10.0, 100.0)]}))  # 500 m, one collision
    b = score_episode(straight_trace(n=501, events_at={50: [{"kind": "stop_sign", "t": 5.0, "x": 50.0}]}))
    agg = aggregate([a, b])
    assert agg["episodes"] == 2
    assert agg["success_rate_pct"] == pytest.approx(50.0)
    assert agg["km_driven"] == pytest.approx(1.0)
    assert agg["collisions_per_km"] == pytest.approx(1.0)
    assert agg["infractions_per_km"] == pytest.approx(2.0)
    assert agg["driving_score_mean"] == pytest.approx((65.0 + 80.0) / 2)
