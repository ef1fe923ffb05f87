"""Array kernels for moving every actor at once: the IDM over many cars, and the leader search of every car
against every road user in one distance query.

Each kernel does, element by element, the arithmetic of the scalar code it replaces (``IDMParams.free`` and
``follow``, the per-car leader loop), so a step over arrays moves the actors as the per-actor
loops did; tests hold them to the scalar reference in ``tests/simharness/scalar_actors.py``.
"""
from __future__ import annotations

import math

import numpy as np

_FAR = 1.0e9  # padding for absent path samples: never the nearest
#: nuPlan's ``is_agent_behind`` (150 degrees): an actor further than this off a heading, seen from the ego's
#: reference point, is behind it. The judge's TTC leaves such actors out; a collision with one that is moving
#: is a rear-end, not the scooter's fault.
BEHIND_DEG = 150.0
_COS_BEHIND = math.cos(math.radians(BEHIND_DEG))


def behind(dx, dy, cos_h, sin_h):
    """Whether an actor at offset (dx, dy) (m, from the ego's reference point) lies behind the heading
    (cos_h, sin_h), as ``BEHIND_DEG`` has it: floats or arrays; never at zero offset."""
    dist = np.hypot(dx, dy)
    return ((dx * cos_h + dy * sin_h) < _COS_BEHIND * dist) & (dist > 1e-9)


def _pow(base: np.ndarray, exp: np.ndarray) -> np.ndarray:
    """``base ** exp`` element by element through libm's ``pow``, as Python's float power: numpy's SIMD power
    differs from it in the last bit now and then, which would part the arrays from the scalar motion."""
    return np.array([b ** e for b, e in zip(base.tolist(), exp.tolist())], float)


def idm_free(v: np.ndarray, idm: np.ndarray) -> np.ndarray:
    """``IDMParams.free`` for rows of ``idm`` = (v0, T, s0, a, b, delta)."""
    return idm[:, 3] * (1 - _pow(v / idm[:, 0], idm[:, 5]))


def idm_follow(v: np.ndarray, gap: np.ndarray, v_lead: np.ndarray, idm: np.ndarray) -> np.ndarray:
    """``IDMParams.follow`` element by element."""
    v0, T, s0, a, b, delta = idm.T
    s_star = s0 + np.maximum(0.0, v * T + v * (v - v_lead) / (2 * np.sqrt(a * b)))
    return a * (1 - _pow(v / v0, delta) - _pow(s_star / np.maximum(gap, 0.05), np.full(len(v), 2.0)))


def leader_accel(cars: np.ndarray, samples: np.ndarray, sample_s: np.ndarray, n_samples: np.ndarray,
                 obstacles: np.ndarray, lateral: np.ndarray, skip: np.ndarray, idm: np.ndarray) -> np.ndarray:
    """The IDM acceleration of each car for its most restrictive leader (+inf without one).

    ``cars``: rows (s, v, half length); ``samples`` (cars x K x 2) / ``sample_s`` (cars x K): each car's path
    ahead every ``SAMPLE_M``, padded past ``n_samples``; ``obstacles``: rows (x, y, speed along heading, cos
    yaw, sin yaw, half length) of every road user; ``lateral``: per obstacle, how close to the path it must be
    to lead; ``skip`` (cars x obstacles): pairs that never lead (a car itself, the scooter for a car ignoring
    it). One distance query: every obstacle against every sample of every car."""
    nc = len(samples)
    out = np.full(nc, np.inf)
    if nc == 0 or len(obstacles) == 0:
        return out
    # the one distance query, in two passes: each car's path box (grown by the 2.6 m reach) against every
    # obstacle (cars x obstacles), then the squared distance to every sample only for the pairs inside a box
    # (a few dozen of ~500 in busy traffic; the full cars x obstacles x samples array cost half this function).
    # Only pairs near enough to lead get the scalar code's hypot, so every pair that leads is measured exactly
    # as there.
    valid = np.arange(samples.shape[1])[None, :] < n_samples[:, None]  # a car without samples: an empty box
    sx, sy = samples[:, :, 0], samples[:, :, 1]
    lo_x = sx.min(axis=1, initial=np.inf, where=valid)[:, None] - 2.7  # 2.7: 2.6 and a margin for rounding
    hi_x = sx.max(axis=1, initial=-np.inf, where=valid)[:, None] + 2.7
    lo_y = sy.min(axis=1, initial=np.inf, where=valid)[:, None] - 2.7
    hi_y = sy.max(axis=1, initial=-np.inf, where=valid)[:, None] + 2.7
    ox, oy = obstacles[None, :, 0], obstacles[None, :, 1]
    box = (ox > lo_x) & (ox < hi_x) & (oy > lo_y) & (oy < hi_y) & (n_samples >= 2)[:, None] & ~skip
    ci, oi = np.nonzero(box)
    if len(ci) == 0:
        return out
    dx = obstacles[oi, None, 0] - samples[ci, :, 0]  # pairs x K
    dy = obstacles[oi, None, 1] - samples[ci, :, 1]
    near = (dx * dx + dy * dy).min(axis=1) < 2.6**2
    ci, oi, dx, dy = ci[near], oi[near], dx[near], dy[near]
    if len(ci) == 0:
        return out
    d = np.hypot(dx, dy)  # pairs x K
    j = d.argmin(axis=1)
    dmin = d[np.arange(len(ci)), j]
    along = sample_s[ci, j] - cars[ci, 0]
    lead = (dmin < 2.5) & (dmin <= lateral[oi]) & (along > 0.3)
    ci, oi, j, along = ci[lead], oi[lead], j[lead], along[lead]
    if len(ci) == 0:
        return out
    last = n_samples[ci] - 1
    ii = np.minimum(j + 1, last)
    t = samples[ci, ii] - samples[ci, np.maximum(ii - 1, 0)]
    n = np.array([math.hypot(tx, ty) or 1.0 for tx, ty in t.tolist()], float)  # the scalar code's norm
    ob = obstacles[oi]
    v_lead = np.maximum(0.0, ob[:, 2] * (ob[:, 3] * t[:, 0] + ob[:, 4] * t[:, 1]) / n)
    acc = idm_follow(cars[ci, 1], along - cars[ci, 2] - ob[:, 5], v_lead, idm[ci])
    np.minimum.at(out, ci, acc)
    return out


def pad_samples(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stack each car's (points K_i x 2, s K_i) path samples into padded arrays (and their counts)."""
    n = np.array([len(s) for _, s in parts], int)
    k = max(int(n.max()) if len(n) else 0, 1)
    q = np.full((len(parts), k, 2), _FAR)
    qs = np.zeros((len(parts), k))
    for i, (pts, s) in enumerate(parts):
        q[i, : len(s)] = pts
        qs[i, : len(s)] = s
    return q, qs, n
