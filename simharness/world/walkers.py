"""Pedestrians: the sidewalk network background walkers wander on, and the walker itself.

A sidewalk runs along each side of every road, ``sidewalk_m`` wide, outside the carriageway and cut
back at the junctions like the lanes. A background walker walks a sidewalk to its end; at a junction
it turns the corner onto the nearest sidewalk of another road, and on the way it crosses at the
road's crosswalk half the time (at a dead end it crosses to the other side). Before stepping onto a
crosswalk it waits while a car or the scooter is on it or heading for it within 3 s (gap acceptance).
It waits, too, while the scooter stands right in its way; after ``STEP_ROUND_AFTER_S`` it steps round it,
as a person would: a scooter that yields to walkers standing in front of it, and walkers who wait for the scooter
in their way, otherwise wait for each other for good (traced in a busy episode that timed out at 442 s, three
walkers 1-2 m ahead of the standing scooter). A scenario walker follows one fixed path after its trigger and never
reacts.
"""
from __future__ import annotations

import math

import numpy as np

from .layout import Crosswalk
from .roads import RoadNetwork, _polyline_offset, _trim, point_polyline
from .vehicles import pose_on

PED_RADIUS = 0.35
PED_HEIGHT = 1.75
#: A background walker waits while the scooter stands this close ahead of it (m, from its centre) ...
IN_THE_WAY_AHEAD_M = PED_RADIUS + 1.4
#: ... and this close to either side of its heading.
IN_THE_WAY_SIDE_M = PED_RADIUS + 0.9
#: A background walker the scooter has kept waiting this long (s) steps round it ...
STEP_ROUND_AFTER_S = 3.0
#: ... passing this far to the side of the scooter's centre (m): half the rider scooter's deck, the walker's radius
#: and room to spare, and rejoining its path twice as far beyond it.
STEP_ROUND_CLEAR_M = 1.5
#: Gap acceptance at a crosswalk: no vehicle on it, none reaching it within this many seconds.
CROSS_GAP_S = 3.0


class Sidewalks:
    """The sidewalk centrelines of a town: ``legs[(road, side)]`` runs from the road's start node to its
    end node, ``side`` +1 on the right of that direction, -1 on the left."""

    def __init__(self, net: RoadNetwork):
        lay = net.layout
        self.net = net
        self.legs: dict[tuple[int, int], np.ndarray] = {}
        self.road = {r.id: r for r in lay.roads}
        for r in lay.roads:
            centre = np.asarray(r.points, float)
            for side in (1, -1):
                off = _polyline_offset(centre, side * (r.width / 2 + lay.sidewalk_m / 2))
                try:
                    self.legs[(r.id, side)] = _trim(off, net.node_radius[r.start], net.node_radius[r.end])
                except Exception:  # a road too short for a sidewalk outside its junctions
                    continue
        self.crosswalk = {(c.road, c.junction): c for c in lay.crosswalks}
        self.length_m = float(sum(_length(p) for p in self.legs.values()))
        self._turns: dict[tuple, tuple] = {}  # (leg, node) -> the turn taken there: pure geometry, computed once

    def oriented(self, key: tuple[int, int], to_node: int) -> np.ndarray:
        """Leg ``key`` as walked toward ``to_node``."""
        pts = self.legs[key]
        return pts if self.road[key[0]].end == to_node else pts[::-1]

    def piece(self, key: tuple[int, int], to_node: int, rng: np.random.Generator) -> tuple[list, tuple, int]:
        """The points of walking leg ``key`` toward ``to_node`` (crossing at its crosswalk half the time) and
        the leg and node the walker stands at afterwards; also the index of the first point on the road, if it
        crosses (-1 otherwise)."""
        pts = self.oriented(key, to_node)
        cw = self.crosswalk.get((key[0], to_node))
        other = (key[0], -key[1])
        if cw is not None and other in self.legs and rng.uniform() < 0.5:
            _, s_here = point_polyline(np.array([cw.x, cw.y]), pts)
            far = self.oriented(other, to_node)
            _, s_far = point_polyline(np.array([cw.x, cw.y]), far)
            a = _cut(pts, 0.0, s_here)
            b = _cut(far, s_far, _length(far))
            return [*a, *b], other, len(a)
        return list(pts), key, -1

    def turn(self, key: tuple[int, int], node: int) -> tuple[tuple[int, int], int]:
        """The leg a walker at the end of ``key`` at ``node`` walks next: the nearest sidewalk of another road
        it can reach without stepping on a carriageway (round the corner, or straight on past a T), else back
        along its own; and the node it then walks toward."""
        if (key, node) not in self._turns:
            self._turns[(key, node)] = self._turn(key, node)
        return self._turns[(key, node)]

    def _turn(self, key: tuple[int, int], node: int) -> tuple[tuple[int, int], int]:
        end = self.oriented(key, node)[-1]
        cands = []
        for k2 in self.legs:
            r2 = self.road[k2[0]]
            if k2[0] == key[0] or node not in (r2.start, r2.end):
                continue
            p = self.legs[k2][0] if r2.start == node else self.legs[k2][-1]
            cands.append((math.hypot(*(p - end)), k2, p))
        best = next((k2 for _, k2, p in sorted(cands) if self._off_road(end, p)), None)
        if best is None:
            best = key
            r = self.road[key[0]]
            return key, (r.start if r.end == node else r.end)
        r = self.road[best[0]]
        return best, (r.end if r.start == node else r.start)

    def _off_road(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether the straight walk a -> b keeps off every carriageway."""
        for f in np.linspace(0.0, 1.0, 7):
            q = a + f * (b - a)
            for r in self.road.values():
                if point_polyline(q, np.asarray(r.points, float))[0] < r.width / 2 + 0.2:
                    return False
        return True


def _length(pts: np.ndarray) -> float:
    return float(np.hypot(*np.diff(pts, axis=0).T).sum())


def _cut(pts: np.ndarray, a: float, b: float) -> list:
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    s = np.concatenate([[a], cum[(cum > a) & (cum < b)], [b]])
    return list(np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=1))


class Pedestrian:
    """A walker: a polyline path (grown as it goes, for background walkers), arc length ``s``, a speed."""

    kind = "pedestrian"
    length = width = 2 * PED_RADIUS

    def __init__(self, aid: int, points, speed: float, *, sidewalks: Sidewalks | None = None,
                 leg: tuple[int, int] | None = None, to_node: int | None = None,
                 rng: np.random.Generator | None = None, crossings: tuple[int, ...] = (), active: bool = True):
        self.id, self.speed = aid, float(speed)
        self.sidewalks, self.leg, self.to_node, self.rng = sidewalks, leg, to_node, rng
        self.points = np.asarray(points, float).reshape(-1, 2)
        self._recum()
        self.cross_s = [float(self.cum[i]) for i in crossings if 0 < i < len(self.cum)]  # where it steps on a road
        self.s = 0.0
        self.v = 0.0
        self.active = active  # False: waits where it is until a scenario starts it
        self.start_at: float | None = None  # a triggered walker starts walking at this time
        self.hidden = False
        self.waited_s = 0.0  # how long the scooter has stood in its way, without a break
        self.round_until = -math.inf  # stepping round the scooter up to this arc length: it does not wait for it

    def _recum(self) -> None:
        d = np.hypot(*np.diff(self.points, axis=0).T)
        self.cum = np.concatenate([[0.0], np.cumsum(d)])
        self._lists = (self.cum.tolist(), self.points[:, 0].tolist(), self.points[:, 1].tolist())
        self._end = self._lists[0][-1]

    @property
    def end(self) -> float:
        """Arc length of the end of its path so far."""
        return self._end

    @property
    def background(self) -> bool:
        return self.sidewalks is not None

    def _grow(self) -> None:
        sw = self.sidewalks
        key, node = sw.turn(self.leg, self.to_node)
        pts, leg, i_cross = sw.piece(key, node, self.rng)
        base = len(self.points)
        self.points = np.vstack([self.points, np.asarray(pts)])
        self._recum()
        if i_cross > 0:
            self.cross_s.append(float(self.cum[base + i_cross]))
        self.leg, self.to_node = leg, node
        # forget what lies well behind, so the arrays stay small on long episodes
        keep = int(np.searchsorted(self.cum, self.s - 5.0))
        if keep > 2:
            shift = float(self.cum[keep])
            self.points = self.points[keep:]
            self._recum()
            self.s -= shift
            self.round_until -= shift
            self.cross_s = [c - shift for c in self.cross_s if c - shift > -10]

    def ready(self, t: float) -> bool:
        """Whether it walks this step at all (started, shown; its path grown ahead); stands still if not."""
        if self.hidden or not self.active or (self.start_at is not None and t < self.start_at - 1e-9):
            self.v = 0.0
            return False
        if self.background:
            while self.s + 3.0 > self._end:
                self._grow()
        return True

    def choose_speed(self, dt: float, vehicles: np.ndarray, in_the_way: bool, scooter_xy) -> None:
        """This step's speed. ``vehicles``: rows (x, y, vx, vy) of the cars and the scooter; ``in_the_way``:
        the scooter, its deck centre at ``scooter_xy``, stands right in its way (a background walker then waits,
        and after ``STEP_ROUND_AFTER_S`` steps round it)."""
        v = self.speed
        if in_the_way and self.background and self.s >= self.round_until:
            self.waited_s += dt
            if self.waited_s + 1e-9 < STEP_ROUND_AFTER_S:
                self.v = 0.0
                return
            self.step_round(scooter_xy)
        elif not in_the_way:
            self.waited_s = 0.0
        ahead = [c for c in self.cross_s if self.s - 1e-6 <= c <= self.s + v * dt + 0.3] if self.cross_s else ()
        if ahead and len(vehicles) and not self._gap_ok(ahead[0], vehicles):
            self.v = 0.0  # wait at the kerb
            return
        self.v = v if self.s < self._end else 0.0

    def step_round(self, obstacle) -> None:
        """Reroute a background walker round ``obstacle`` (x, y) ahead: sideways to ``STEP_ROUND_CLEAR_M`` from it,
        on the side of its own line away from it, past it, and back onto its path twice that far beyond it."""
        x, y, yaw = self.pose()
        c, si = math.cos(yaw), math.sin(yaw)
        rx, ry = obstacle[0] - x, obstacle[1] - y
        along, lat = rx * c + ry * si, -rx * si + ry * c
        off = lat + (-STEP_ROUND_CLEAR_M if lat > 0 else STEP_ROUND_CLEAR_M)  # its line, to the left of its own
        back = self.s + max(along, 0.0) + 2 * STEP_ROUND_CLEAR_M  # the diagonal back keeps its distance
        while back > self._end:
            self._grow()

        def beside(a):  # the point ``a`` m along its heading on its new line
            return x + a * c - off * si, y + a * si + off * c

        side = [beside(min(0.6, max(along - 0.3, 0.1))), beside(along + 0.5)]  # the sidestep taken before it
        before, after = _cut(self.points, 0.0, self.s), _cut(self.points, back, self._end)
        before = before if self.s > 1e-9 else before[:1]  # (a cut of no length is two equal points)
        new_len = _length(np.array([before[-1], *side, after[0]]))
        self.points = np.array(before + side + after)
        self._recum()
        s0, old_len = self.s, back - self.s

        def moved(cs):
            """A kerb's arc length on the new path: one within the detour keeps its place along it, so the walker
            still waits for a gap there."""
            if cs <= s0:
                return cs
            return cs + new_len - old_len if cs > back else s0 + (cs - s0) * new_len / old_len

        self.cross_s = [moved(cs) for cs in self.cross_s]
        self.round_until = s0 + new_len
        self.waited_s = 0.0

    def _gap_ok(self, s_cross: float, vehicles: np.ndarray) -> bool:
        i = min(int(np.searchsorted(self.cum, s_cross)), len(self.cum) - 1)
        j = min(i + 1, len(self.points) - 1)
        mid = (self.points[i] + self.points[min(j + 1, len(self.points) - 1)]) / 2
        rel = mid - vehicles[:, :2]
        d = np.hypot(rel[:, 0], rel[:, 1])
        closing = (rel[:, 0] * vehicles[:, 2] + rel[:, 1] * vehicles[:, 3]) / np.maximum(d, 1e-6)
        return not bool(np.any((d < 5.0) | ((closing > 0.2) & (d - 5.0 < closing * CROSS_GAP_S))))

    def pose(self) -> tuple[float, float, float]:
        return pose_on(*self._lists, self.s)


def crosswalk_path(cw: Crosswalk, sidewalk_m: float, start_side: int) -> np.ndarray:
    """A scenario walker's path straight over crosswalk ``cw``, from the sidewalk on ``start_side``
    (+1: the end its ``yaw`` points away from) to the far sidewalk's middle."""
    ux, uy = math.cos(cw.yaw), math.sin(cw.yaw)
    half = cw.length / 2 + sidewalk_m / 2
    a = np.array([cw.x - start_side * half * ux, cw.y - start_side * half * uy])
    b = np.array([cw.x + start_side * half * ux, cw.y + start_side * half * uy])
    return np.stack([a, b])
