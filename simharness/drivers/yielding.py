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
"""
from __future__ import annotations

import math

import numpy as np

HORIZON_S = 4.0
DT_S = 0.25
WINDOW_M = 20.0
LATERAL_MARGIN_M = 0.5
TIME_MARGIN_S = 1.0
CLEARANCE_M = 1.0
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
