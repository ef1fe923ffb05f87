"""The runtime safety filter: stops inside braking distance, only for echoes in the scooter's corridor, releases with
hysteresis, says when it intervened, and reads its config from a bundle manifest or a file (bad config: one line)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from edgebc.runtime import BundleError, load
from edgebc.runtime.safety import (
    SafetyFilter,
    SafetyFilterConfig,
    SafetyFilterError,
    SafetyGate,
    config_file_text,
    load_config,
)
from edgebc.testing.toybundle import with_manifest_section

INF = math.inf
CLEAR = [INF] * 5
#: A step brake of 3.5 m/s^2 (the earlier scooter's): the corridor tests run at 3-4 m/s, under its 16.3 km/h cap.
STEP = {"decel_mps2": 3.5, "jerk_mps3": None}
CFG = SafetyFilterConfig(**STEP)  # beams at -60, -25, 0, 25, 60 degrees
NARROW = SafetyFilterConfig(beam_cone_deg=0.0, **STEP)  # each echo taken on its beam's axis


def ahead(d: float) -> list[float]:
    """An echo straight ahead at ``d`` metres, nothing elsewhere."""
    return [INF, INF, d, INF, INF]


@pytest.fixture(scope="module")
def forward_bundle(tmp_path_factory):
    from edgebc.testing.toybundle import write_toy_bundle

    return write_toy_bundle(tmp_path_factory.mktemp("fwd") / "bundle", constant="forward")


@pytest.fixture(scope="module")
def forward_policy(forward_bundle):
    return load(forward_bundle)


def test_stopping_distance_is_braking_plus_latency_plus_margin():
    c = SafetyFilterConfig(decel_mps2=5.0, jerk_mps3=None, latency_s=0.2, margin_m=0.3)
    assert c.stopping_distance_m(0.0) == pytest.approx(0.3)
    assert c.stopping_distance_m(5.0) == pytest.approx(25 / 10 + 1.0 + 0.3)
    assert c.stopping_distance_m(-1.0) == pytest.approx(0.3)  # rolling back is not faster


def test_a_ramped_brake_needs_the_ramp_s_distance_too():
    c = SafetyFilterConfig(decel_mps2=2.0, jerk_mps3=2.5, latency_s=0.2, margin_m=0.3)
    # full braking reached (5 >= 2^2 / 2.5): v^2 / 2a plus v a / 2j
    assert c.stopping_distance_m(5.0) == pytest.approx(25 / 4 + 5 * 2 / 5 + 1.0 + 0.3)
    # a short stop never reaches it: v sqrt(v / j)
    assert c.stopping_distance_m(1.0) == pytest.approx(1.0 * math.sqrt(1 / 2.5) + 0.2 + 0.3)
    # a step brake is written to a file as jerk inf, and reads back as the same stopping distance
    step = SafetyFilterConfig(decel_mps2=2.0, jerk_mps3=None)
    assert SafetyFilterConfig(decel_mps2=2.0, jerk_mps3=math.inf).stopping_distance_m(5.0) == pytest.approx(
        step.stopping_distance_m(5.0))
    # a brake that must first ramp out an acceleration in force needs more room
    assert c.stopping_distance_m(3.0, accel=2.0) > c.stopping_distance_m(3.0) + 3.0 * 2.0 / 2.5
    # the default is the rider-limited scooter's, so its speed cap sits far under the earlier 16.3 km/h
    d = SafetyFilterConfig()
    assert d.stopping_distance_m(10.2 / 3.6) > 4.0 > d.stopping_distance_m(10.0 / 3.6)


def test_gate_engages_inside_the_stopping_distance_only():
    need = CFG.stopping_distance_m(4.0)
    assert not SafetyGate(CFG).check(ahead(need + 0.05), 4.0)
    assert SafetyGate(CFG).check(ahead(need - 0.05), 4.0)
    assert not SafetyGate(CFG).check(ahead(need - 0.05), 2.0)  # slower: the same echo is far enough
    assert not SafetyGate(CFG).check(CLEAR, 4.0)  # below the speed cap (16.3 km/h)


def test_only_echoes_in_the_corridor_count():
    # A wall 1.2 m to the right seen by the -60 degree beam: beside the scooter, not in its way.
    side = 1.2 / math.sin(math.radians(60))
    assert not SafetyGate(CFG).check([side, INF, INF, INF, INF], 3.0)
    # The same beam's echo of a box at the front corner (0.3 m across) is in the way.
    corner = 0.3 / math.sin(math.radians(60))
    g = SafetyGate(NARROW)
    assert g.check([corner, INF, INF, INF, INF], 3.0)
    assert g.nearest_m == pytest.approx(corner * math.cos(math.radians(60)))
    behind = SafetyGate(SafetyFilterConfig(beam_angles_deg=(0.0, 180.0), **STEP))
    assert not behind.check([INF, 0.3], 3.0)  # a beam pointing back never stops forward motion


def test_an_echo_anywhere_in_the_cone_counts():
    # 1.2 m along the 25 degree beam is 0.51 m to the left on its axis (outside the 0.4 m corridor), but the
    # cone's inner edge (17.5 degrees) puts it 0.36 m across: it may be in the way.
    assert not SafetyGate(NARROW).check([INF, INF, INF, 1.2, INF], 4.0)
    assert SafetyGate(CFG).check([INF, INF, INF, 1.2, INF], 4.0)


def test_a_turn_is_checked_along_its_arc(forward_policy):
    """A box 0.8 m out on the -25 degree beam at 2 m/s (stopping distance 1.1 m): going straight or turning
    right into it stops, turning left away from it does not."""
    from edgebc.runtime.policy import Decision

    ranges = [INF, 0.8, INF, INF, INF]
    probs = np.full(4, 0.25, np.float32)
    for action, stops in (("forward", True), ("right", True), ("left", False)):
        f = SafetyFilter(forward_policy, NARROW)
        out = f.filter(Decision(action, ["forward", "left", "right", "stop"].index(action), probs, 0.1), ranges, 2.0)
        assert (out.action == "stop") is stops, action
        assert out.intervened is stops


def test_nan_and_inf_readings_are_no_echo():
    assert not SafetyGate(CFG).check([math.nan, INF, math.nan, INF, INF], 4.0)


def test_release_needs_clear_frames_beyond_the_release_distance():
    c = SafetyFilterConfig(release_frames=3, release_margin_m=0.5, margin_m=0.4)
    g = SafetyGate(c)
    assert g.check(ahead(0.3), 0.0)
    # At rest the stopping distance is the margin (0.4 m): 0.7 m is clear of it but not of the release distance.
    for _ in range(10):
        assert g.check(ahead(0.7), 0.0)
    assert g.check(ahead(1.0), 0.0) and g.check(ahead(1.0), 0.0)
    assert g.check(ahead(0.3), 0.0)  # one close echo starts the count again
    assert g.check(ahead(1.0), 0.0) and g.check(ahead(1.0), 0.0)
    assert not g.check(ahead(1.0), 0.0)  # the third clear frame in a row releases
    assert g.engagements == 1 and not g.check(CLEAR, 0.0)


def test_filter_overrides_a_forward_policy_and_says_so(forward_policy):
    f = SafetyFilter(forward_policy, CFG)
    img = np.zeros(forward_policy.spec.shape, np.uint8)
    free = f.act(img, ranges=CLEAR, speed=4.0)
    assert free.action == "forward" and free.intervened is False
    stopped = f.act(img, ranges=ahead(1.0), speed=4.0)
    assert stopped.action == "stop" and stopped.action_id == 3 and stopped.intervened is True
    assert np.array_equal(stopped.probs, free.probs)  # what the policy thought stays visible
    for _ in range(4):
        f.act(img, ranges=ahead(1.0), speed=0.5)
    assert f.stats() == {"interventions": 1, "override_frames": 5, "engagements": 1, "speed_cap_frames": 0}
    f.reset()
    assert f.stats() == {"interventions": 0, "override_frames": 0, "engagements": 0, "speed_cap_frames": 0}


def test_speed_is_capped_where_the_sensors_cannot_see_far_enough_to_stop(forward_policy):
    img = np.zeros(forward_policy.spec.shape, np.uint8)
    f = SafetyFilter(forward_policy, SafetyFilterConfig(decel_mps2=3.5, jerk_mps3=None, sensor_range_m=4.0))
    v_cap = 4.5  # v^2 / 7 + 0.15 v + 0.4 = 4.0 at 4.52 m/s
    assert f.act(img, ranges=CLEAR, speed=v_cap - 0.1).action == "forward"
    capped = f.act(img, ranges=CLEAR, speed=v_cap + 0.1)
    assert capped.action == "stop" and capped.intervened
    assert f.act(img, ranges=CLEAR, speed=v_cap - 0.1).action == "forward"  # no hysteresis: a cap, not an echo
    assert f.stats() == {"interventions": 0, "override_frames": 0, "engagements": 0, "speed_cap_frames": 1}
    free = SafetyFilter(forward_policy, SafetyFilterConfig(decel_mps2=3.5, jerk_mps3=None, sensor_range_m=None))
    assert free.act(img, ranges=CLEAR, speed=6.0).action == "forward"


def test_a_policy_that_stops_by_itself_is_not_an_intervention(forward_policy):
    from edgebc.runtime.policy import Decision

    f = SafetyFilter(forward_policy)
    stop = Decision("stop", 3, np.array([0, 0, 0, 1], np.float32), 0.1)
    out = f.filter(stop, ahead(0.5), 3.0)
    assert out.action == "stop" and not out.intervened
    assert f.stats()["interventions"] == 0 and f.gate.engaged


def test_wrong_number_of_beams_is_one_line():
    with pytest.raises(SafetyFilterError, match="got 3 range readings.*5 beams"):
        SafetyGate(CFG).check([1.0, 2.0, 3.0], 1.0)


def test_config_file_round_trip_toml_and_json(tmp_path):
    cfg = SafetyFilterConfig(decel_mps2=3.5, jerk_mps3=5.0, latency_s=0.3, release_frames=8,
                             beam_angles_deg=(-30.0, 0.0, 30.0))
    (tmp_path / "f.toml").write_text(config_file_text(cfg))
    assert load_config(tmp_path / "f.toml") == cfg
    (tmp_path / "f.json").write_text(json.dumps({"format": "edgebc.safety_filter", "format_version": 1,
                                                 "margin_m": 1.0}))
    assert load_config(tmp_path / "f.json") == SafetyFilterConfig(margin_m=1.0)


@pytest.mark.parametrize("text, message", [
    ('format = "edgebc.safety_filter"\nformat_version = 1\ndecel = 4.0\n', "unknown field `decel`"),
    ('format = "edgebc.safety_filter"\nformat_version = 1\ndecel_mps2 = -4.0\n', "decel_mps2: expected `float` > 0"),
    ('format = "edgebc.safety_filter"\nformat_version = 1\nrelease_frames = 0\n', "release_frames: expected `int` >="),
    ('format = "edgebc.safety_filter"\nformat_version = 1\nbeam_angles_deg = [0.0, 0.0]\n', "lists a beam twice"),
    ('format = "edgebc.noise"\nformat_version = 1\n', "format is 'edgebc.noise'"),
    ('format = "edgebc.safety_filter"\nformat_version = 7\n', "format_version 7 is not supported"),
    ("decel_mps2 = [", "is not valid TOML"),
])
def test_bad_config_file_is_one_line(tmp_path, text, message):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(SafetyFilterError, match=message) as e:
        load_config(p)
    assert "\n" not in str(e.value) and str(p) in str(e.value)


def test_missing_config_file_is_one_line(tmp_path):
    with pytest.raises(SafetyFilterError, match="not found"):
        load_config(tmp_path / "nope.toml")


def _with_section(src, dst, section):
    return with_manifest_section(src, dst, "safety_filter", section)


def test_manifest_section_round_trip_and_old_manifests_load(tmp_path, forward_bundle, forward_policy):
    assert forward_policy.bundle.manifest.safety_filter is None  # a bundle without the section loads as before
    assert SafetyFilter.for_policy(forward_policy).config == SafetyFilterConfig()
    cfg = SafetyFilterConfig(decel_mps2=4.0, margin_m=0.8)
    b = _with_section(forward_bundle, tmp_path / "b", cfg.to_dict() | {"beam_angles_deg": list(cfg.beam_angles_deg)})
    policy = load(b)
    assert policy.bundle.manifest.safety_filter == cfg
    assert SafetyFilter.for_policy(policy).config == cfg
    given = SafetyFilterConfig(margin_m=2.0)
    assert SafetyFilter.for_policy(policy, given).config == given  # a file the user names wins


def test_signed_bundle_with_a_section_verifies(tmp_path, forward_bundle):
    from edgebc.testing.toybundle import sign_toy_bundle

    b = _with_section(forward_bundle, tmp_path / "b", {"margin_m": 0.6})
    pub = sign_toy_bundle(b, tmp_path / "keys")
    policy = load(b, trusted_keys=[pub])
    assert policy.trusted and policy.bundle.manifest.safety_filter.margin_m == 0.6


def test_bad_manifest_section_is_one_line(tmp_path, forward_bundle):
    b = _with_section(forward_bundle, tmp_path / "b", {"latency_s": "fast"})
    with pytest.raises(BundleError, match=r"safety_filter.latency_s: expected `float`, got `str`") as e:
        load(b)
    assert "\n" not in str(e.value)


def test_an_accelerating_scooter_is_stopped_earlier_than_a_cruising_one():
    c = SafetyFilterConfig(decel_mps2=2.0, jerk_mps3=2.5, control_period_s=0.1)
    d = (c.stopping_distance_m(2.2) + c.stopping_distance_m(2.2, accel=2.0)) / 2  # between the two needs
    cruising = SafetyGate(c)
    assert not cruising.check(ahead(d), 2.2) and not cruising.check(ahead(d), 2.2)
    speeding_up = SafetyGate(c)
    assert not speeding_up.check(ahead(d), 2.0)  # the first check has no speed before it: no acceleration
    assert speeding_up.check(ahead(d), 2.2)  # +0.2 m/s in 0.1 s: 2 m/s^2 the brake must ramp out first


def test_a_step_brake_config_survives_its_file(tmp_path):
    """A step brake (jerk None) has no TOML null and files hold finite numbers only: it is written as a ramp so
    steep it is a step, and reads back with the same stopping distance."""
    from edgebc.runtime.safety import SafetyFilterConfig, config_file_text, load_config

    cfg = SafetyFilterConfig(jerk_mps3=None, decel_mps2=3.5)
    path = tmp_path / "step.toml"
    path.write_text(config_file_text(cfg))
    back = load_config(path)
    for v in (0.5, 3.0, 5.56):
        assert abs(back.stopping_distance_m(v) - cfg.stopping_distance_m(v)) < 1e-6
