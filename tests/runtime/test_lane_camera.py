"""The map matcher with a lane camera: its offset reading puts the estimate where across the lane the scooter
really is (which neither the fixes nor the map can tell), its reading of where the markings end pins the
along-track error before a junction, and one wrong reading (the neighbour's line) is not followed."""
from __future__ import annotations

import math

import numpy as np
import pytest
from test_map_matching import CONSUMER, DT, FIX_EVERY, HALF, SPEED, biased_fixes, drive, road_x

from edgebc.runtime.localization import LaneMap, LaneReading, LocalizationError, MapMatcher


def marked_map(lanes, connectors=()) -> LaneMap:
    """Lanes (marked, with the distance to their end) and connectors (unmarked) as one LaneMap."""
    lines = [*lanes, *connectors]
    to_end = []
    for i, p in enumerate(lines):
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
        to_end.append(cum[-1] - cum[:-1] if i < len(lanes) else np.full(len(p) - 1, np.inf))
    marked = np.concatenate([np.full(len(p) - 1, i < len(lanes)) for i, p in enumerate(lines)])
    return LaneMap(np.concatenate([p[:-1] for p in lines]), np.concatenate([p[1:] for p in lines]),
                   np.full(len(marked), 2 * HALF), "test map", marked, np.concatenate(to_end))


def ride(m: MapMatcher, truth, fixes, readings, seed=0):
    x, y, yaw, rate = truth
    out = [m.reset(np.random.default_rng(seed), fixes[0])]
    for k in range(1, len(x)):
        out.append(m.update(SPEED, float(rate[k]), DT, fixes[k] if k % FIX_EVERY == 0 else None, readings[k]))
    return np.array(out)


def test_the_offset_reading_finds_a_scooter_that_rides_off_its_lane_centre():
    """The scooter rides 0.8 m left of its lane's centre (where a wrong estimate once steered it): the ride-start
    pin and the fixes leave the estimate near the centre; the camera's offset reading moves it to the truth."""
    east, west = road_x()
    truth = drive(east[:150] + [0.0, 0.8])
    fixes = biased_fixes(truth, (0.0, 0.0), 2.1, 3.0)
    rng = np.random.default_rng(5)
    readings = [LaneReading(0.8 + 0.15 * rng.normal(), 0.0) for _ in fixes]
    lanes = marked_map([east, west])
    blind = ride(MapMatcher(lanes, CONSUMER), truth, fixes, [None] * len(fixes))
    seeing = ride(MapMatcher(lanes, CONSUMER), truth, fixes, readings)
    late = slice(50, None)
    err = [np.abs(e[late, 1] - truth[1][late]).mean() for e in (blind, seeing)]
    assert err[1] < 0.2 and err[1] < 0.35 * err[0]


def test_where_the_markings_end_pins_the_along_track_error_before_the_junction():
    east, west = road_x(80.0)
    truth = drive(east)
    fixes = biased_fixes(truth, (1.2, 0.0), 2.1, 3.0)  # consumer GNSS, 1.2 m ahead along the road all the way
    end_ahead = 80.0 - truth[0]
    rng = np.random.default_rng(6)
    readings = [LaneReading(0.15 * rng.normal(), 0.0,
                            e + (0.1 + 0.03 * e) * rng.normal() if 0.5 <= e <= 20 else None) for e in end_ahead]
    lanes = marked_map([east, west])
    blind = ride(MapMatcher(lanes, CONSUMER), truth, fixes, [None] * len(fixes))
    seeing = ride(MapMatcher(lanes, CONSUMER), truth, fixes, readings)
    near = (end_ahead < 8.0) & (end_ahead > 1.0)  # the last metres before the junction mouth
    assert near.sum() > 10
    err = [np.abs(e[near, 0] - truth[0][near]).mean() for e in (blind, seeing)]
    assert err[0] > 0.8 and err[1] < 0.3


def test_a_reading_off_the_neighbours_line_is_not_followed():
    east, west = road_x()
    truth = drive(east[:100])
    fixes = biased_fixes(truth, (0.0, 0.0), 0.5, 1.0)
    rng = np.random.default_rng(7)
    readings = [LaneReading(0.05 * rng.normal(), 0.0) for _ in fixes]
    readings[60] = LaneReading(2 * HALF, 0.0)  # one frame read a lane width out
    est = ride(MapMatcher(marked_map([east, west]), CONSUMER), truth, fixes, readings)
    assert abs(est[60, 1] - est[59, 1]) < 0.1
    assert np.abs(est[40:, 1] - truth[1][40:]).max() < 0.3


def test_no_reading_where_no_lane_is_marked_costs_nothing():
    """A connector is not marked: a reading that no particle's lane can explain weights them all alike."""
    east, west = road_x(30.0)
    lanes = marked_map([east], [west])
    m = MapMatcher(lanes, CONSUMER)
    m.reset(np.random.default_rng(0), (10.0, HALF, math.pi))  # on the unmarked westbound piece
    before = m.logw.copy()
    m.update(0.0, 0.0, 0.0, None, LaneReading(0.3, 0.0, 5.0))
    assert m.lane_readings == 1 and np.allclose(m.logw - m.logw.max(), before - before.max())


def test_a_malformed_marking_or_end_is_one_line():
    a, b, w = np.zeros((2, 2)), np.ones((2, 2)), np.ones(2)
    with pytest.raises(LocalizationError, match="marked"):
        LaneMap(a, b, w, marked=np.ones(3, bool))
    with pytest.raises(LocalizationError, match="to_end"):
        LaneMap(a, b, w, to_end=np.array([1.0, np.nan]))
