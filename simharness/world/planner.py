"""Global planner (shortest lane path A->B, waypoints every metre) and local planner (the next waypoints ahead).

A ``Route`` also lists where along it the scooter may have to stop: the stop lines of controlled
junctions it crosses and the obstacles standing on it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import networkx as nx
import numpy as np

from ..errors import SimError
from .roads import RoadNetwork

WAYPOINT_SPACING_M = 1.0  # route resolution: 1-2 m keeps turns smooth at 1.5 m look-ahead spacing
LOOKAHEAD_SPACING_M = 1.5  # spacing of the local planner's waypoints in the path image
OBSTACLE_CLEARANCE_M = 1.5  # stop this far before an obstacle's near face


@dataclass(frozen=True)
class RouteStop:
    """A place along the route where the scooter may have to stop: ``s`` is the arc length of the stop point."""

    s: float
    kind: str  # "light" | "stop_sign" | "obstacle"
    ref: int
    x: float
    y: float


@dataclass
class Route:
    waypoints: np.ndarray  # N x 2, every WAYPOINT_SPACING_M
    s: np.ndarray  # arc length of each waypoint
    speed_limit: np.ndarray  # m/s at each waypoint
    segments: list[int]
    stops: list[RouteStop] = field(default_factory=list)

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    @property
    def start(self) -> np.ndarray:
        return self.waypoints[0]

    @property
    def goal(self) -> np.ndarray:
        return self.waypoints[-1]

    def point_at(self, s: np.ndarray | float) -> np.ndarray:
        s = np.clip(s, 0.0, self.length_m)
        return np.stack(
            [np.interp(s, self.s, self.waypoints[:, 0]), np.interp(s, self.s, self.waypoints[:, 1])], axis=-1
        )

    def heading_at(self, s: float) -> float:
        a, b = self.point_at(max(0.0, s - 0.5)), self.point_at(min(self.length_m, s + 0.5))
        return math.atan2(b[1] - a[1], b[0] - a[0])


def plan_route(net: RoadNetwork, start_xy, goal_xy, start_heading: float | None = None) -> Route:
    """The shortest route along lanes from the lane nearest ``start_xy`` to the lane nearest ``goal_xy``.

    Lanes blocked by an obstacle are avoided when any other way exists.
    """
    sa, s0, _ = net.nearest_lane(float(start_xy[0]), float(start_xy[1]), start_heading)
    gb, s1, _ = net.nearest_lane(float(goal_xy[0]), float(goal_xy[1]))
    g = net.graph
    free = net.free_graph(keep=(sa.id, gb.id))
    path = None
    for graph in (free, g):
        try:
            if sa.id == gb.id and s1 > s0 + 2.0:
                path = [sa.id]
            elif sa.id == gb.id:  # goal behind on the same lane: go round the block
                best = None
                for c in graph.successors(sa.id):
                    try:
                        p = nx.shortest_path(graph, c, gb.id, weight="weight")
                    except nx.NetworkXNoPath:
                        continue
                    cost = sum(net.segments[k].length for k in p)
                    if best is None or cost < best[0]:
                        best = (cost, [sa.id, *p])
                path = best[1] if best else None
            else:
                path = nx.shortest_path(graph, sa.id, gb.id, weight="weight")
        except nx.NetworkXNoPath:
            path = None
        if path:
            break
    if not path:
        raise SimError(
            f"no route from {tuple(np.round(start_xy, 1))} to {tuple(np.round(goal_xy, 1))}: the lanes are not "
            "connected"
        )
    pieces, limits = [], []
    for k, sid in enumerate(path):
        seg = net.segments[sid]
        a = s0 if k == 0 else 0.0
        b = s1 if k == len(path) - 1 else seg.length
        pts = _cut(seg.points, seg.cum, a, b)
        prev = next((q for q in reversed(pieces) if len(q)), None)
        if prev is not None and len(pts) and np.allclose(pts[0], prev[-1]):
            pts = pts[1:]
        pieces.append(pts)
        limits.append(np.full(len(pts), seg.speed_limit))
    dense = np.concatenate([p for p in pieces if len(p)])
    dense_lim = np.concatenate([lim for lim in limits if len(lim)])
    keep = np.concatenate([[True], np.hypot(*np.diff(dense, axis=0).T) > 1e-6])
    dense, dense_lim = dense[keep], dense_lim[keep]
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))])
    if cum[-1] < 2 * WAYPOINT_SPACING_M:
        raise SimError("start and goal are too close for a route (< 2 m apart)")
    s = np.linspace(0.0, cum[-1], int(math.ceil(cum[-1] / WAYPOINT_SPACING_M)) + 1)
    wps = np.stack([np.interp(s, cum, dense[:, 0]), np.interp(s, cum, dense[:, 1])], axis=1)
    lim = dense_lim[np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(dense_lim) - 1)]
    route = Route(wps, s, lim, list(path))
    route.stops = _route_stops(net, route, path, s0)
    return route


def _cut(points: np.ndarray, cum: np.ndarray, a: float, b: float) -> np.ndarray:
    if b <= a:
        return points[:0]
    inner = (cum > a) & (cum < b)
    s = np.concatenate([[a], cum[inner], [b]])
    return np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], axis=1)


def _route_stops(net: RoadNetwork, route: Route, path: list[int], s0: float) -> list[RouteStop]:
    stops = []
    # Stop lines: the end of each lane on the path (except the last, which the goal cuts short).
    s_acc = -s0
    for k, sid in enumerate(path):
        seg = net.segments[sid]
        s_acc += seg.length
        if k < len(path) - 1 and seg.stop_control is not None and s_acc > 0:
            kind, ref = seg.stop_control
            x, y = seg.points[-1]
            stops.append(RouteStop(float(min(s_acc, route.length_m)), kind, ref, float(x), float(y)))
    # Obstacles: every stretch of the route that passes through one.
    for o in net.layout.obstacles:
        d = np.hypot(*(route.waypoints - [o.x, o.y]).T)
        lw = min(net.segments[path[0]].lane_width, 3.5)
        inside = d < max(o.length, o.width) / 2 + lw / 2
        idx = np.flatnonzero(inside & ~np.concatenate([[False], inside[:-1]]))
        for i in idx:
            s_stop = max(0.0, route.s[i] - OBSTACLE_CLEARANCE_M)
            x, y = route.point_at(s_stop)
            stops.append(RouteStop(float(s_stop), "obstacle", o.id, float(x), float(y)))
    return sorted(stops, key=lambda r: r.s)


class LocalPlanner:
    """Tracks the scooter along its route: arc-length progress, signed lateral offset, the next waypoints."""

    def __init__(self, route: Route, n_waypoints: int = 10, spacing: float = LOOKAHEAD_SPACING_M):
        self.route = route
        self.n = n_waypoints
        self.spacing = spacing
        self._i = 0

    def project(self, x: float, y: float) -> tuple[float, float]:
        """(arc length s, signed lateral offset, + = left of the route) of the nearest route point,
        searched in a window around the last one so that a route crossing itself does not jump."""
        r = self.route
        lo, hi = max(0, self._i - 5), min(len(r.s) - 1, self._i + 40)
        a, b = r.waypoints[lo:hi], r.waypoints[lo + 1 : hi + 1]
        if len(a) == 0:
            a, b = r.waypoints[-2:-1], r.waypoints[-1:]
            lo = len(r.s) - 2
        ab = b - a
        L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
        p = np.array([x, y])
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / L2, 0, 1)
        q = a + t[:, None] * ab
        d = np.hypot(*(q - p).T)
        k = int(np.argmin(d))
        self._i = lo + k
        s = float(r.s[lo + k] + t[k] * math.sqrt(L2[k]))
        cross = ab[k, 0] * (p[1] - a[k, 1]) - ab[k, 1] * (p[0] - a[k, 0])
        return s, float(math.copysign(d[k], cross))

    def speed_limit(self) -> float:
        """The road's speed limit (m/s) where the scooter was last projected."""
        return float(self.route.speed_limit[min(self._i, len(self.route.s) - 1)])

    def waypoints(self, s: float) -> np.ndarray:
        """The route point under the scooter followed by the next ``n`` waypoints, (n+1) x 2."""
        return self.route.point_at(s + self.spacing * np.arange(self.n + 1))
