"""Cars on lanes: a path through the lane graph and the Intelligent Driver Model (Treiber et al. 2000).

A car's acceleration is the IDM's for the most restrictive of its leaders: the car, pedestrian or
scooter ahead on its path, a red (or stoppable yellow) light's stop line, an unserved stop sign's
line, and a junction another road user holds. Junctions are taken in turns: a car claims the
junction when it gets within its braking distance of the entry and nobody else holds it, and keeps
the claim until its rear has left; the scooter holds a junction while it is inside or about to enter.
"""
from __future__ import annotations

import math
from bisect import bisect_left
from dataclasses import dataclass

import numpy as np

from .roads import RoadNetwork

CAR_LENGTH, CAR_WIDTH, CAR_HEIGHT = 4.5, 1.8, 1.5
#: The deceleration no IDM leader can ask beyond (an emergency stop on dry asphalt).
MAX_DECEL = 8.0
LOOKAHEAD_M = 40.0
#: Lateral distance from a car's path within which an object ahead is its leader.
LEADER_LATERAL_M = {"vehicle": 1.3, "scooter": 1.5, "pedestrian": 1.9}
STOP_SIGN_SERVE_M = 3.0
SAMPLE_M = 2.0


@dataclass(frozen=True)
class IDMParams:
    v0: float  # desired speed, m/s
    T: float = 1.5  # time headway, s
    s0: float = 2.0  # minimum gap, m
    a: float = 1.5  # maximum acceleration, m/s^2
    b: float = 3.0  # comfortable braking, m/s^2
    delta: float = 4.0

    @classmethod
    def draw(cls, rng: np.random.Generator, v0: float, spread: float = 0.2) -> "IDMParams":
        """The defaults with every parameter (the road's limit as v0 included) scaled by U(1 - spread, 1 + spread)."""
        f = rng.uniform(1 - spread, 1 + spread, 6)
        base = cls(v0)
        return cls(*(float(x * k) for x, k in zip((base.v0, base.T, base.s0, base.a, base.b, base.delta), f)))

    def row(self) -> tuple[float, ...]:
        """(v0, T, s0, a, b, delta): one row of the array the IDM kernels of ``kinematics`` take."""
        return (self.v0, self.T, self.s0, self.a, self.b, self.delta)

    def free(self, v: float) -> float:
        return self.a * (1 - (v / self.v0) ** self.delta)

    def follow(self, v: float, gap: float, v_lead: float) -> float:
        s_star = self.s0 + max(0.0, v * self.T + v * (v - v_lead) / (2 * math.sqrt(self.a * self.b)))
        return self.a * (1 - (v / self.v0) ** self.delta - (s_star / max(gap, 0.05)) ** 2)


def pose_on(cum: list, xs: list, ys: list, s: float) -> tuple[float, float, float]:
    """(x, y, heading) at arc length ``s`` of a polyline given as plain lists (scalar math: a numpy call per
    actor per step cost more than the physics)."""
    n = len(cum)
    s = min(max(s, 0.0), cum[-1])
    i = min(max(bisect_left(cum, s), 1), n - 1)
    seg = cum[i] - cum[i - 1]
    f = (s - cum[i - 1]) / seg if seg > 1e-12 else 0.0
    dx, dy = xs[i] - xs[i - 1], ys[i] - ys[i - 1]
    return xs[i - 1] + f * dx, ys[i - 1] + f * dy, math.atan2(dy, dx)


class LanePath:
    """Consecutive segments of the lane graph as one polyline, grown at its far end (a random next
    connector at each junction) as the car drives. Records the stop lines and junctions along it."""

    def __init__(self, net: RoadNetwork, seg_ids: list[int], rng: np.random.Generator):
        self.net, self.rng = net, rng
        self.last: int | None = None
        self.points = np.zeros((0, 2))
        self.cum = np.zeros(0)
        self.controls: list[tuple[float, str, int]] = []  # (s of the stop line, kind, ref)
        self.junctions: list[tuple[float, float, int]] = []  # (s entering, s leaving, node)
        self._length = 0.0
        for sid in seg_ids:
            self._append(sid)

    @property
    def length(self) -> float:
        return self._length

    def _append(self, sid: int) -> None:
        seg = self.net.segments[sid]
        s_start = self.length
        if len(self.points):
            pts = seg.points[1:] if np.allclose(seg.points[0], self.points[-1]) else seg.points
            d = np.hypot(*np.diff(np.vstack([self.points[-1:], pts]), axis=0).T)
            self.cum = np.concatenate([self.cum, self.cum[-1] + np.cumsum(d)])
            self.points = np.vstack([self.points, pts])
        else:
            self.points, self.cum = seg.points.copy(), seg.cum.copy()
        self._length = float(self.cum[-1]) if len(self.cum) else 0.0
        self._lists = (self.cum.tolist(), self.points[:, 0].tolist(), self.points[:, 1].tolist())
        self._ds = np.arange(0.0, self.length + 1e-9, SAMPLE_M)  # the path every SAMPLE_M, for leader search
        self._dxy = np.stack([np.interp(self._ds, self.cum, self.points[:, 0]),
                              np.interp(self._ds, self.cum, self.points[:, 1])], axis=1)
        if seg.kind == "lane" and seg.stop_control is not None:
            self.controls.append((self.length, *seg.stop_control))
        if seg.kind == "connector":
            self.junctions.append((s_start, self.length, seg.from_node))
        self.last = sid

    def extend_to(self, s: float) -> None:
        while self.length < s:
            succ = sorted(self.net.graph.successors(self.last))
            if not succ:
                return
            self._append(succ[int(self.rng.integers(len(succ)))])

    def pose(self, s: float) -> tuple[float, float, float]:
        return pose_on(*self._lists, s)

    def sample(self, s0: float, s1: float) -> tuple[np.ndarray, np.ndarray]:
        """Path points every ``SAMPLE_M`` from the last one at or before ``s0`` up to ``s1``."""
        i0, i1 = int(s0 // SAMPLE_M), int(s1 // SAMPLE_M) + 1
        return self._dxy[i0:i1], self._ds[i0:i1]


class Vehicle:
    """A car: its lane path, arc length ``s`` of its centre, speed, IDM parameters and scenario flags."""

    kind = "vehicle"
    length, width, height = CAR_LENGTH, CAR_WIDTH, CAR_HEIGHT

    def __init__(self, aid: int, path: LanePath, s: float, v: float, idm: IDMParams, *, ignore_controls=False,
                 ignore_scooter=False, end_s: float | None = None, active: bool = True):
        self.id, self.path, self.s, self.v, self.idm = aid, path, float(s), float(v), idm
        self.ignore_controls, self.ignore_scooter = ignore_controls, ignore_scooter
        self.end_s = end_s  # leaves the world (hidden) when its centre gets here
        self.active = active  # False: parked where it is until a scenario starts it
        self.hidden = False
        self.forced_decel: float | None = None  # a scenario's hard brake, m/s^2
        self.served: set[float] = set()  # stop-sign lines (by s) already stopped at
        self.claim: int | None = None  # the junction node it holds
        self.accel = 0.0

    def rules_accel(self, t: float, acc: float, lights: dict, claims: dict[int, int],
                    scooter_claims: set[int]) -> float:
        """This control step's acceleration: ``acc`` (the free road's or the leader's IDM, whichever is less)
        limited by the stop lines and junctions ahead; ``claims``: junction node -> holder id, updated here,
        so cars must be handled in id order."""
        path, p = self.path, self.idm
        v, half = self.v, self.length / 2
        front = self.s + half
        while path.controls and path.controls[0][0] < self.s - 10.0:
            path.controls.pop(0)
        stop_here = None  # a control asks to stop at this s (junction entry)
        if not self.ignore_controls:
            for s_line, kind, ref in path.controls:
                gap = s_line - front
                if gap < -0.5 or gap > LOOKAHEAD_M:
                    continue
                if kind == "light":
                    state = lights[ref].state(t)
                    stop = state == "red" or (state == "yellow" and gap > v * v / (2 * p.b) + 0.5)
                else:
                    if v < 0.1 and gap < STOP_SIGN_SERVE_M:
                        self.served.add(s_line)
                    stop = s_line not in self.served
                if stop and gap > -0.5:
                    acc = min(acc, p.follow(v, gap + 0.3, 0.0))
                    stop_here = s_line if stop_here is None else min(stop_here, s_line)
        for s_in, s_out, node in path.junctions:
            if s_out < self.s - half:
                if self.claim == node:
                    claims.pop(node, None)
                    self.claim = None
                continue
            if self.claim == node:
                break
            gap = s_in - front
            if gap > v * v / (2 * 3.0) + 3.0 or (stop_here is not None and stop_here <= s_in + 0.1):
                break
            held = claims.get(node)
            busy = (held is not None and held != self.id) or (node in scooter_claims and not self.ignore_scooter)
            if busy and v * v / (2 * max(gap, 0.05)) < 6.0:
                acc = min(acc, p.follow(v, gap + 0.3, 0.0))
            else:
                if held is None:
                    claims[node] = self.id
                self.claim = node
            break
        return min(max(float(acc), -MAX_DECEL), p.a)

    def pose(self) -> tuple[float, float, float]:
        return self.path.pose(self.s)
