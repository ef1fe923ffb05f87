"""Collisions by class and fault: only at-fault ones are penalised and fail the episode; old results still read;
other helpers' per-episode counts pass through ``extra`` into the aggregate."""
from __future__ import annotations

import pytest

from edgebc.simharness.judge.scoring import PENALTY, EpisodeResult, Trace, aggregate, dedup_collisions, score_episode


def drive(events_at, n=11):
    tr = Trace()
    for i in range(n):
        tr.record({"t": i * 0.1, "x": float(i), "y": 0.0, "speed": 10.0, "events": events_at.get(i, []),
                   "completion": i / (n - 1), "route_length_m": n - 1.0, "termination": "goal" if i == n - 1 else None})
    return tr


def hit(what, t, x, speed=None, actor=None, **kw):
    e = {"kind": "collision", "with": what, "t": t, "x": x, "y": 0.0, **kw}
    if speed is not None:
        e |= {"speed": speed, "at_fault": speed >= 0.1}
    if actor is not None:
        e["actor"] = actor
    return e


def test_scooter_hitting_a_walker_is_at_fault_and_pays_the_pedestrian_penalty():
    r = score_episode(drive({5: [hit("pedestrian", 0.5, 5.0, speed=3.0, actor=1)]}))
    assert not r.success
    assert r.penalty == pytest.approx(PENALTY["pedestrian"])
    assert r.collisions_by_class() == {"pedestrian": 1, "vehicle": 0, "static": 0, "building": 0}
    assert r.to_dict()["collisions_at_fault_n"] == 1


def test_walker_hitting_a_scooter_at_rest_is_counted_but_not_penalised():
    r = score_episode(drive({5: [hit("pedestrian", 0.5, 5.0, speed=0.0, actor=1)]}))
    assert r.success and r.penalty == pytest.approx(1.0) and r.driving_score == pytest.approx(100.0)
    assert len(r.collisions) == 1 and r.collisions[0]["at_fault"] is False
    assert r.collisions_by_class(fault=False)["pedestrian"] == 1 and r.infractions == 0
    agg = aggregate([r])
    assert agg["collisions"] == 1 and agg["collisions_at_fault"] == 0
    assert agg["collisions_not_at_fault_by_class"]["pedestrian"] == 1


def test_buildings_are_their_own_class_with_the_static_penalty():
    r = score_episode(drive({2: [hit("building", 0.2, 2.0)], 9: [hit("obstacle", 0.9, 9.0)]}))
    assert r.collisions_by_class() == {"pedestrian": 0, "vehicle": 0, "static": 1, "building": 1}
    assert r.penalty == pytest.approx(0.65 * 0.65)
    assert aggregate([r])["collisions_at_fault_by_class"]["building"] == 1


def test_old_events_without_fault_keys_are_at_fault():
    r = score_episode(drive({5: [{"kind": "collision", "with": "vehicle", "t": 0.5, "x": 5.0, "y": 0.0}]}))
    assert not r.success and r.penalty == pytest.approx(PENALTY["vehicle"])
    assert r.collisions[0]["at_fault"] is True


def test_two_walkers_hit_together_are_two_collisions_one_walker_scraped_is_one():
    two = [hit("pedestrian", 0.5, 5.0, speed=3.0, actor=1), hit("pedestrian", 0.6, 5.2, speed=3.0, actor=2)]
    assert len(dedup_collisions(two)) == 2
    same = [hit("pedestrian", 0.5, 5.0, speed=3.0, actor=1), hit("pedestrian", 0.7, 5.4, speed=3.0, actor=1)]
    assert len(dedup_collisions(same)) == 1


def test_old_results_json_episodes_still_load_and_aggregate():
    old = {"id": "e0", "success": False, "termination": "goal", "completion_pct": 100.0, "penalty": 0.65,
           "driving_score": 65.0, "route_length_m": 100.0, "distance_m": 100.0, "time_s": 20.0,
           "mean_speed_mps": 5.0, "lateral_dev_mean_m": 0.1, "lateral_dev_max_m": 0.3, "offroad_pct": 0.0,
           "collisions": [{"kind": "collision", "with": "building", "t": 3.0, "x": 1.0, "y": 2.0}],
           "red_lights": 0, "stop_signs": 0, "steps": 200, "collisions_n": 1, "infractions": 1}
    r = EpisodeResult.from_dict(old)
    agg = aggregate([r])
    assert agg["collisions_at_fault_by_class"]["building"] == 1 and agg["safety"] == {}


def test_extra_counts_are_summed_and_reported_per_km():
    a, b = score_episode(drive({})), score_episode(drive({}))
    a.extra, b.extra = {"interventions_n": 3, "note": "x"}, {"interventions_n": 1}
    d = a.to_dict()
    assert d["interventions_n"] == 3 and EpisodeResult(**{k: d[k] for k in EpisodeResult.__dataclass_fields__}).extra
    agg = aggregate([a, b])  # 20 m driven
    assert agg["interventions_n"] == 4 and agg["interventions_per_km"] == pytest.approx(200.0)
    assert "note" not in agg
