"""On perceived tracks the yielding rule holds a yield past its last conflicting prediction, so noisy track
velocities cannot turn one stop into stop-go chatter at speed; down to a creep it lets go, so a walker who is
not crossing cannot keep the scooter standing for good."""
from __future__ import annotations

from edgebc.runtime.actions import Action
from edgebc.simharness.drivers.yielding import CREEP_SPEED, HOLD_S, YieldHold
from edgebc.simharness.env import DrivingEnv
from edgebc.simharness.world.actors import TrafficDensity
from edgebc.simharness.world.planner import RouteStop
from edgebc.simharness.world.town import t_junction

STOP = RouteStop(12.0, "actor", 3, 0.0, 12.0)


def test_a_yield_lasts_hold_s_after_its_last_conflict_and_asking_twice_gives_the_same_answer():
    hold, v = YieldHold(), CREEP_SPEED + 1.0
    assert hold.update(0.0, None, v) is None  # nothing asked yet, nothing held
    assert hold.update(1.0, STOP, v) is STOP
    assert hold.update(1.0 + HOLD_S / 2, None, v) is STOP
    assert hold.update(1.0 + HOLD_S / 2, None, v) is STOP  # the same step again
    assert hold.update(1.0 + HOLD_S, None, v) is STOP
    assert hold.update(1.0 + HOLD_S + 0.1, None, v) is None
    hold.update(5.0, STOP, v)
    hold.reset()
    assert hold.update(5.1, None, v) is None  # a new episode forgets


def test_a_yield_is_held_below_the_creep_speed_while_the_scooter_pulls_away_past_it():
    # As the runtime hold: the speed the lead ahead at the present acceleration is what meets the creep speed.
    pulling, reading_now = YieldHold(), YieldHold(lead_s=0.0)
    v = CREEP_SPEED - 0.3  # 0.3 m/s under it, gaining 2 m/s^2
    for h in (pulling, reading_now):
        h.update(0.0, STOP, v - 0.2)
        h.update(0.1, None, v - 0.2)
    assert pulling.update(0.2, None, v) is STOP
    assert reading_now.update(0.2, None, v) is None
    assert pulling.update(0.3, None, v) is None  # steady under it: let go


def test_a_yield_is_not_held_at_a_creep():
    hold = YieldHold()
    hold.update(0.0, STOP, 4.0)
    assert hold.update(0.3, None, CREEP_SPEED - 0.1) is None
    assert hold.update(0.4, STOP, 0.0) is STOP  # a fresh conflict still stops it


def _after_one_conflict(monkeypatch, hold: YieldHold | None, seconds: float = 2.5):
    """(t since the conflict, speed, action) of the perceived rule driving on after one conflicting step at speed
    (``hold`` None: the rule without a hold, ``--expert-sees tracks``)."""
    with DrivingEnv(t_junction(), traffic=TrafficDensity(walkers_per_km=0.01), yield_cue="perceived") as env:
        env.reset(seed=0, options={"route": ((1.75, -40.0), (1.75, 38.0))})
        while env.state.speed < CREEP_SPEED + 2.0:
            env.step(Action.FORWARD)
        asked = {"n": 0}

        def once(s, speed, circles=None):  # the conflict test says "conflict" on the first step only
            asked["n"] += 1
            return STOP if circles is not None and asked["n"] == 1 else None

        monkeypatch.setattr(env, "_actor_stop", once)
        if hold is not None:
            env._yield_hold = hold
        t0, seen = env.t, []
        for _ in range(int(round(seconds * env.control_hz))):
            a, v = env.perceived_expert_action(hold is not None), env.state.speed
            seen.append((env.t - t0, v, a))
            env.step(a)
    return seen


def test_one_conflict_at_speed_keeps_the_scooter_braking_for_the_hold_and_then_it_drives_on(monkeypatch):
    held = _after_one_conflict(monkeypatch, YieldHold())
    once = _after_one_conflict(monkeypatch, YieldHold(hold_s=0.0))
    plain = _after_one_conflict(monkeypatch, None)  # --expert-sees tracks: no hold at all
    assert plain == once
    stops = [t for t, _, a in held if a == Action.STOP]
    assert len(stops) > 3 and max(stops) <= HOLD_S + 1e-6  # more than the step that conflicted, no longer than the hold
    assert held[-1][2] != Action.STOP  # then it drives on
    assert [a for _, _, a in once].count(Action.STOP) == 1
    # the rider-limited brake needs about 0.7 s to bite: after one stop step the scooter speeds on toward the
    # conflict (3.6 -> 5.6 m/s here); held, it is braking before it reaches 4.3 m/s
    assert max(v for _, v, _ in held) < max(v for _, v, _ in once) - 1.0
