"""StopHold: a policy's stop held for H s past its last stop while the scooter is not slower than the creep speed,
released at once below it (stop lines, lights), renewed by each new stop, counted, and refused with one clear
message for a bad setting."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from edgebc.runtime.actions import ACTIONS, Action
from edgebc.runtime.decision import Decision
from edgebc.runtime.stop_hold import (
    CREEP_SPEED_MPS,
    HOLD_S,
    LEAD_S,
    SpeedAhead,
    StopHold,
    StopHoldError,
    check_lead,
    check_settings,
)

F, L, S = int(Action.FORWARD), int(Action.LEFT), int(Action.STOP)
PERIOD = 0.1  # a 10 Hz control loop


def said(action: int) -> Decision:
    return Decision(ACTIONS[action], action, np.full(4, 0.25, np.float32), 0.1)


def drive(hold: StopHold, actions, speeds) -> list[Decision]:
    """The hold's answers to a scripted sequence of policy actions, one per control period, at ``speeds``."""
    if isinstance(speeds, (int, float)):
        speeds = [speeds] * len(actions)
    return [hold.filter(said(a), v, k * PERIOD) for k, (a, v) in enumerate(zip(actions, speeds))]


def test_stop_is_held_for_the_hold_time_above_the_creep_speed_then_released():
    hold = StopHold()
    out = drive(hold, [S] + [F] * 15, 5.0)
    ids = [d.action_id for d in out]
    # said at t = 0: held on t = 0.1 .. 1.0 (10 steps), forward again from t = 1.1
    assert ids == [S] * 11 + [F] * 5
    assert [d.intervened for d in out] == [False] + [True] * 10 + [False] * 5
    assert hold.stats() == {"holds": 1, "held_frames": 10}
    assert out[3].probs is not None and out[3].latency_ms == 0.1  # the policy's own figures stay


def test_a_turn_is_held_as_well_and_a_longer_hold_lasts_longer():
    ids = [d.action_id for d in drive(StopHold(hold_s=1.5), [S] + [L] * 20, 5.0)]
    assert ids == [S] * 16 + [L] * 5


def test_below_the_creep_speed_the_hold_lets_go_so_a_stop_sign_releases_it():
    # Standing at a stop line (speed 0), the policy says go: it goes at once, however recent its stop (the motor's
    # jerk-limited start: 0.01 m/s after 0.1 s).
    out = drive(StopHold(), [S, S, F, F], [0.0, 0.0, 0.0, 0.01])
    assert [d.action_id for d in out] == [S, S, F, F]
    # Braking through the creep speed, the hold lets go on the step the speed is below it.
    speeds = [4.0, 3.0, 2.0, CREEP_SPEED_MPS, 1.4, 1.0]
    ids = [d.action_id for d in drive(StopHold(), [S, F, F, F, F, F], speeds)]
    assert ids == [S, S, S, S, F, F]


def test_a_scooter_pulling_away_is_held_before_its_brake_would_let_it_pass_the_creep_speed():
    # Standing at 0.5 m/s after a stop, then pulling away at 2 m/s^2: 0.4 s after the stop, at 0.7 m/s, it gains
    # 1 m/s in the 0.5 s look-ahead, so the stop is held from there; read as it is, the speed holds it only at 1.5.
    speeds = [0.5, 0.5, 0.5, 0.5, 0.7, 0.9, 1.1, 1.3, 1.5]
    actions = [S, F, F, F, F, F, F, F, F]
    ahead = [d.action_id for d in drive(StopHold(), actions, speeds)]
    now = [d.action_id for d in drive(StopHold(lead_s=0.0), actions, speeds)]
    assert ahead == [S, F, F, F, S, S, S, S, S]
    assert now == [S] + [F] * 7 + [S]
    # Braking or steady, the look-ahead adds nothing: the hold lets go below the creep speed as before.
    assert [d.action_id for d in drive(StopHold(), [S, F, F, F], [2.0, 1.6, 1.2, 1.2])] == [S, S, F, F]


def test_speed_ahead_reads_the_last_acceleration_and_repeats_itself_at_the_same_time():
    ahead = SpeedAhead(0.5)
    assert ahead.update(1.0, 0.0) == 1.0  # no acceleration known yet
    assert ahead.update(1.2, 0.1) == pytest.approx(1.2 + 2.0 * 0.5)
    assert ahead.update(1.2, 0.1) == pytest.approx(1.2 + 2.0 * 0.5)  # the same step asked again
    assert ahead.update(1.0, 0.2) == 1.0  # slowing: the speed as it is
    assert SpeedAhead(0.0).update(3.0, 0.3) == 3.0
    assert check_lead("0.25") == 0.25 and check_lead(0) == 0.0
    for bad, want in (("x", "is not a number"), (-0.1, "out of range"), (9, "out of range")):
        with pytest.raises(StopHoldError, match=want):
            check_lead(bad)


def test_each_new_stop_renews_the_hold_and_counts_once():
    hold = StopHold()
    # stop, go x5, stop, go x12: the second stop at t = 0.6 holds until 1.6; each stop's hold counts once
    ids = [d.action_id for d in drive(hold, [S] + [F] * 5 + [S] + [F] * 12, 5.0)]
    assert ids == [S] * 17 + [F] * 2
    assert hold.stats() == {"holds": 2, "held_frames": 15}
    hold.reset()
    assert hold.stats() == {"holds": 0, "held_frames": 0}
    assert hold.filter(said(F), 5.0, 0.0).action_id == F  # nothing held after a reset


def test_act_wraps_a_policy():
    class Scripted:
        name = "scripted"

        def __init__(self):
            self.actions = iter([S, F, F])

        def act(self, image, **kw):
            return said(next(self.actions))

    hold = StopHold(Scripted(), hold_s=0.15)
    img = np.zeros((64, 64), np.uint8)
    assert [hold.act(img, speed=3.0, t=t).action_id for t in (0.0, 0.1, 0.2)] == [S, S, F]
    assert hold.name == "scripted"


def test_defaults_are_the_yielding_rules_held_yield():
    from edgebc.simharness.drivers import yielding

    assert (HOLD_S, CREEP_SPEED_MPS) == (yielding.HOLD_S, yielding.CREEP_SPEED)
    assert StopHold().settings() == {"hold_s": HOLD_S, "creep_speed_mps": CREEP_SPEED_MPS, "lead_s": LEAD_S}
    assert LEAD_S == yielding.YieldHold().lead_s


@pytest.mark.parametrize("hold_s, creep, want", [
    ("abc", 1.5, "stop-hold hold 'abc' is not a number"),
    (0, 1.5, "stop-hold hold 0 is out of range"),
    (-1, 1.5, "out of range"),
    (math.inf, 1.5, "out of range"),
    (math.nan, 1.5, "out of range"),
    (11, 1.5, "out of range"),
    (1.0, -0.5, "stop-hold creep speed -0.5 is out of range"),
    (1.0, None, "stop-hold creep speed None is not a number"),
])
def test_bad_settings_are_refused_with_the_fix(hold_s, creep, want):
    with pytest.raises(StopHoldError, match="give the hold in seconds") as e:
        check_settings(hold_s, creep)
    assert want in str(e.value)
    with pytest.raises(StopHoldError):
        StopHold(hold_s=hold_s, creep_speed_mps=creep)


def test_good_settings_come_back_as_floats():
    assert check_settings("1.5", "0") == (1.5, 0.0)


def unsure(p_stop: float, go: int = F) -> Decision:
    """A stop said with probability ``p_stop``; ``go`` the likeliest other action."""
    probs = np.full(4, (1 - p_stop) / 4, np.float32)
    probs[S], probs[go] = p_stop, probs[go] + (1 - p_stop) / 2
    return Decision(ACTIONS[S], S, probs, 0.1)


def test_the_standoff_release_asks_the_frame_without_its_tracks_once_the_scooter_has_stood_long_enough():
    hold = StopHold(standoff_s=2.0)
    asked = []
    clear = lambda: asked.append(1) or said(L)  # noqa: E731 (with the actors erased the policy would turn left)
    out = [hold.filter(unsure(0.8), 0.0, k * PERIOD, clear=clear) for k in range(30)]
    # 2 s of stops at a standstill stand; from then each unsure stop becomes what the clear frame says
    assert [d.action_id for d in out[:20]] == [S] * 20
    assert [d.action_id for d in out[20:]] == [L] * 10 and all(d.intervened for d in out[20:])
    assert len(asked) == 10  # the second inference runs only on the steps the release considers
    assert hold.stats()["released_frames"] == 10 and hold.settings()["standoff_s"] == 2.0


def test_a_sure_stop_a_stop_kept_without_the_actors_and_a_frame_not_given_are_never_released():
    go = lambda: said(F)  # noqa: E731
    hold = StopHold(standoff_s=2.0)
    sure = [hold.filter(unsure(0.995), 0.0, k * PERIOD, clear=go) for k in range(40)]
    assert {d.action_id for d in sure} == {S}  # a red light's disc: stands as long as it says so
    hold = StopHold(standoff_s=2.0)
    line = [hold.filter(unsure(0.8), 0.0, k * PERIOD, clear=lambda: said(S)) for k in range(40)]
    assert {d.action_id for d in line} == {S} and hold.stats()["released_frames"] == 0  # a stop line, no actor
    hold = StopHold(standoff_s=2.0)
    assert {hold.filter(unsure(0.8), 0.0, k * PERIOD).action_id for k in range(40)} == {S}  # no frame to ask


def test_moving_starts_the_wait_again_and_without_a_release_an_unsure_stop_stands():
    go = lambda: said(F)  # noqa: E731
    hold = StopHold(standoff_s=2.0)
    # stood 1.5 s, then rolled at the creep speed for a step (a stop above it is held, and the wait restarts)
    speeds = [0.0] * 15 + [CREEP_SPEED_MPS] + [0.0] * 24
    out = [hold.filter(unsure(0.8), v, k * PERIOD, clear=go) for k, v in enumerate(speeds)]
    first = next(k for k, d in enumerate(out) if d.action_id != S)
    assert first == 16 + 20  # 2 s after the wait restarted, not 2 s after the first stop
    plain = StopHold()  # the default: no release
    assert {plain.filter(unsure(0.8), 0.0, k * PERIOD, clear=go).action_id for k in range(100)} == {S}
    assert "standoff_s" not in plain.settings() and "released_frames" not in plain.stats()


def test_act_releases_by_asking_the_policy_about_the_frame_with_its_tracks_erased():
    from edgebc.runtime.imagespec import TRACK_VALUE, without_tracks

    class Policy:  # stops while a track is drawn, unsure; goes on the clear frame
        spec = SimpleNamespace(tracks=True)
        name = "p"

        def act(self, image):
            return unsure(0.8) if (image == TRACK_VALUE).any() else said(F)

    frame = np.zeros((8, 8), np.uint8)
    frame[2, 2], frame[5, :] = TRACK_VALUE, 255
    assert (without_tracks(frame)[5] == 255).all() and not (without_tracks(frame) == TRACK_VALUE).any()
    hold = StopHold(Policy(), standoff_s=1.0)
    out = [hold.act(frame, speed=0.0, t=k * PERIOD).action_id for k in range(15)]
    assert out[:10] == [S] * 10 and out[10:] == [F] * 5


@pytest.mark.parametrize("standoff, sure, want", [
    (0, 0.99, "stop-hold standoff wait 0 is out of range"),
    (61, 0.99, "out of range"),
    ("x", 0.99, "is not a number"),
    (3, 0, "stop-hold sure stop 0 is out of range"),
    (3, 1.01, "out of range"),
])
def test_bad_standoff_settings_are_refused_with_the_fix(standoff, sure, want):
    with pytest.raises(StopHoldError, match="give the standoff wait in seconds") as e:
        StopHold(standoff_s=standoff, sure_stop=sure)
    assert want in str(e.value)
