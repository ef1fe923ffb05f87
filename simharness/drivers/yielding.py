"""The expert's yielding rule (privileged: it reads every actor's true position and velocity).

Each actor (a pedestrian as one circle of 0.35 m, a car as three of 0.95 m along its length) is
predicted at constant velocity for ``HORIZON_S`` seconds, every ``DT_S``. The scooter is assumed to
go on: accelerate at its ``max_accel`` to its top speed along the route. There is a conflict when,
at some predicted time t, the actor covers a stretch of the route (within its radius plus the
scooter's half width plus ``LATERAL_MARGIN_M``) within ``WINDOW_M`` ahead of the scooter's front,
and the scooter would be there between t - ``TIME_MARGIN_S`` and t + ``TIME_MARGIN_S`` (its deck plus
0.5 m in front). On a conflict the scooter stops; the stop point (where the disc is drawn) lies
``CLEARANCE_M`` before the first route point the actor covers. A lead car is a conflict exactly while
going on would close on it within the horizon, so the scooter follows it stop-and-go at a safe gap.
Actors behind the scooter moving its way (followers) are left to yield themselves.

On perceived tracks (``YieldHold``) a yield, once asked for, is held for ``HOLD_S`` after the last step whose
prediction conflicted, as a planner damps stop/go chatter on noisy tracks, until the scooter is down to
``CREEP_SPEED``: from there it edges on, and a fresh conflict stops it within about 1.5 m.
"""
from __future__ import annotations

import math

import numpy as np

from edgebc.runtime.stop_hold import CREEP_SPEED_MPS, LEAD_S, SpeedAhead, still_held
from edgebc.runtime.stop_hold import HOLD_S as STOP_HOLD_S

#: What the expert yields to (edge-collect, edge-run and the perceived bench take ``--expert-sees``): ``truth``,
#: every actor's true state (privileged); ``tracks``, the perceived tracks; ``tracks-held``, those with the held
#: yield (``YieldHold``).
EXPERT_SEES = ("truth", "tracks", "tracks-held")
HORIZON_S = 4.0
DT_S = 0.25
WINDOW_M = 20.0
LATERAL_MARGIN_M = 0.5
TIME_MARGIN_S = 1.0
CLEARANCE_M = 1.0
#: How long a yield on perceived tracks outlives its last conflicting prediction (s, ``HOLD_S``), and the speed
#: below which it does not (m/s, ``CREEP_SPEED``): the runtime stop hold's figures, one rule for both. A camera
#: track's velocity is noise-dominated: on a walker standing 14 m ahead, +-2-3 m/s per axis from step to step
#: with the camera preset, so the conflict test flickers (stop, go, go, stop, ...) and each "go" step speeds the
#: scooter toward the walker: its rider-limited brake needs about 0.7 s to bite. Without the hold the rule on the
#: tracks hit 3 of 20 crosswalk walkers (in the two traced it had first asked to stop 13 and 20 m out) and 12
#: cars, 88.3 % success on the issue's 120-episode suite; with it 95.8 %, no walker and 5 cars (4 red-light
#: runners and a crossing car). Not below the creep speed: held at rest, the next flicker would renew the hold
#: before it ran out and the scooter would stand for good beside a walker who is not crossing (47.5 % success, 72
#: of 120 episodes blocked, when the hold applied at every speed). From 1.5 m/s the rider-limited stop takes
#: about 1.5 m.
HOLD_S, CREEP_SPEED = STOP_HOLD_S, CREEP_SPEED_MPS
_T = np.arange(0.0, HORIZON_S + 1e-9, DT_S)


def go_front(t: np.ndarray, s_front: float, speed: float, v_max: float, accel: float) -> np.ndarray:
    """Arc length of the scooter's front at times ``t`` if it goes on (accelerating to ``v_max``)."""
    speed = min(max(speed, 0.0), v_max)
    t = np.maximum(t, 0.0)
    t_acc = (v_max - speed) / accel
    acc = speed * t + 0.5 * accel * t * t
    cruise = speed * t_acc + 0.5 * accel * t_acc**2 + v_max * (t - t_acc)
    return s_front + np.where(t < t_acc, acc, cruise)


def actor_conflict(route, s_front: float, x: float, y: float, yaw: float, speed: float, circles, *,
                   v_max: float, accel: float, deck_length: float, half_width: float) -> tuple[float, int] | None:
    """(route s of the stop point, actor id) of the nearest conflict, or None."""
    ids, xy, vel, rad = circles
    if not len(ids):
        return None
    reach = WINDOW_M + 3.0 + HORIZON_S * np.hypot(vel[:, 0], vel[:, 1])
    rel = xy - (x, y)
    near = np.hypot(rel[:, 0], rel[:, 1]) < reach
    c, s = math.cos(yaw), math.sin(yaw)
    long = rel[:, 0] * c + rel[:, 1] * s
    along = vel[:, 0] * c + vel[:, 1] * s
    follower = (long < -0.3) & (along > 0.7 * np.hypot(vel[:, 0], vel[:, 1]))
    keep = np.flatnonzero(near & ~follower)
    if not len(keep):
        return None
    sw = np.arange(s_front - 0.5, min(s_front + WINDOW_M, route.length_m) + 1e-9, 0.5)
    if len(sw) < 2:
        return None
    pts = route.point_at(sw)
    pred = xy[keep, None, :] + vel[keep, None, :] * _T[None, :, None]  # C x K x 2
    d = np.hypot(pred[:, :, None, 0] - pts[None, None, :, 0], pred[:, :, None, 1] - pts[None, None, :, 1])
    hit = d < (rad[keep] + half_width + LATERAL_MARGIN_M)[:, None, None]  # C x K x W
    any_hit = hit.any(axis=2)
    if not any_hit.any():
        return None
    s_lo = np.where(hit, sw[None, None, :], np.inf).min(axis=2)
    s_hi = np.where(hit, sw[None, None, :], -np.inf).max(axis=2)
    upper = go_front(_T + TIME_MARGIN_S, s_front, speed, v_max, accel) + 0.5
    lower = go_front(_T - TIME_MARGIN_S, s_front, speed, v_max, accel) - deck_length - 0.3
    lower = np.where(_T - TIME_MARGIN_S <= 0, -np.inf, lower)
    conflict = any_hit & (s_lo <= upper[None, :]) & (s_hi >= lower[None, :])
    if not conflict.any():
        return None
    ci, ki = np.nonzero(conflict)
    best = int(np.argmin(s_lo[ci, ki]))
    s_stop = max(s_front, float(s_lo[ci[best], ki[best]]) - CLEARANCE_M)
    return s_stop, int(ids[keep[ci[best]]])


class YieldHold:
    """The yielding rule's memory on perceived tracks: ``update(t, stop, speed)`` -> ``stop``, or while none is
    asked for, the last one asked for within ``HOLD_S`` seconds as long as the scooter is not slower than
    ``CREEP_SPEED`` (its speed ``lead_s`` ahead at its present acceleration, as the runtime hold reads it:
    ``edgebc.runtime.stop_hold.SpeedAhead``). Calling it again at the same ``t`` repeats the answer."""

    def __init__(self, hold_s: float = HOLD_S, creep_speed: float = CREEP_SPEED, lead_s: float = LEAD_S):
        self.hold_s, self.creep_speed, self.lead_s = hold_s, creep_speed, lead_s
        self.reset()

    def reset(self) -> None:
        self.stop, self.t = None, -math.inf
        self._ahead = SpeedAhead(self.lead_s)

    def update(self, t: float, stop, speed: float):
        ahead = self._ahead.update(speed, t)
        if stop is not None:
            self.stop, self.t = stop, t
            return stop
        return self.stop if still_held(t, self.t, ahead, self.hold_s, self.creep_speed) else None
