"""Global planner (shortest lane path A->B, waypoints every metre) and local planner (the next waypoints ahead).

A ``Route`` also lists where along it the scooter may have to stop (the stop lines of controlled
junctions it crosses) and the speed limit in force at each waypoint: the road's, or a slow zone's where
the waypoint lies inside one. A route never passes through an obstacle: lanes swing around parked ones
(``roads.passing_line``), and a route whose corridor would still touch one is refused with a SimError.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import networkx as nx
import numpy as np

from ..errors import SimError
from .layout import Obstacle, SpeedZone
from .roads import RoadNetwork, footprint, onto_pieces, piece_columns
from .scooter import ScooterSpec

WAYPOINT_SPACING_M = 1.0  # route resolution: 1-2 m keeps turns smooth at 1.5 m look-ahead spacing
LOOKAHEAD_SPACING_M = 1.5  # spacing of the local planner's waypoints in the path image
#: The controller slows this gently ahead of a lower limit (below the scooter's 1.5 m/s^2 service brake, and
#: within reach of worn brakes), so it enters a slow zone at the zone's limit.
LIMIT_DECEL = 1.2  # m/s^2
#: ... and ahead of a corner, to the speed that keeps lateral acceleration at the scooter's cap there: a
#: rider-limited scooter slows too gently to shed speed once the turn has begun (entering at 15 km/h it ran
#: 1.6 m wide of a junction turn, the path out of view), so it slows before, as a rider does.
CORNER_LAT_ACCEL = ScooterSpec().max_lateral_accel  # m/s^2
CORNER_MIN_SPEED = 1.5  # m/s: no corner of a road network asks less
#: ... and reaches that limit this far before the zone: one control period at 20 km/h (0.56 m), plus the
#: motor's lag behind its commanded speed, plus the jerk-limited profile's lag behind a falling cap (3 m left
#: the scooter 0.4 km/h over a school zone's limit on entering it).
LIMIT_LEAD_M = 5.0
#: Passing a view-blocking box (a parked car, a van, a skip) the controller holds this speed (m/s), from the box's
#: rear to just past its front: a walker stepping out from behind it is seen late, and the scooter has to stop in
#: what is left. From 10 km/h a rider-limited stop (3 m/s^2, 3 m/s^3 onset) takes 2.8 m, plus 1.1 m for the 0.3 s
#: track start-up and the 0.1 s control period: inside the 5 m at which a jaywalker steps out (scenarios.py).
#: From 20 km/h it takes 8.1 m, and the privileged expert hit 11 of 20 jaywalkers on the rider scooter.
CAUTION_SPEED = 10 / 3.6
#: ... for a box of at least this height (m: it hides a walker from the 1.2 m sensor) whose nearest edge lies
#: within this distance of the route's line (m: a car on the kerb beside the lane is 2 m from its centre) ...
CAUTION_MIN_HEIGHT_M = 1.0
CAUTION_REACH_M = 3.0
#: ... from this far behind its rear to this far past its front (m: a walker steps out at its front bumper).
CAUTION_BEFORE_M, CAUTION_AFTER_M = 1.0, 2.0


@dataclass(frozen=True)
class RouteStop:
    """A place along the route where the scooter may have to stop: ``s`` is the arc length of the stop point."""

    s: float
    kind: str  # "light" | "stop_sign" on a route; "actor" for the env's yielding stops
    ref: int
    x: float
    y: float


@dataclass
class Route:
    waypoints: np.ndarray  # N x 2, every WAYPOINT_SPACING_M
    s: np.ndarray  # arc length of each waypoint
    speed_limit: np.ndarray  # m/s in force at each waypoint: the road's, or a slow zone's inside one
    segments: list[int]
    stops: list[RouteStop] = field(default_factory=list)
    zones: tuple[SpeedZone, ...] = ()  # the slow zones the route passes through
    road_limit: np.ndarray | None = None  # m/s of the roads alone (None: speed_limit, there being no zones)
    caution: np.ndarray | None = None  # m/s past view-blocking boxes (``with_caution``; None: none), not a legal limit
    speed_cap: np.ndarray = field(init=False)  # m/s the controller allows: the limit, lowered ahead of a lower one

    def __post_init__(self) -> None:
        if self.road_limit is None:
            self.road_limit = self.speed_limit
        want = np.minimum(self.speed_limit, corner_speed(self.waypoints, self.s))
        if self.caution is not None:
            want = np.minimum(want, self.caution)
        self.speed_cap = braking_profile(self.s, want)

    def with_caution(self, boxes) -> "Route":
        """This route with the controller slowed to ``CAUTION_SPEED`` past every view-blocking box beside it
        (``layout.Obstacle`` records: a town's parked cars and a scenario's). The same route when none is close
        enough; a new one otherwise (routes are shared between episodes, never changed)."""
        spans = [sp for sp in (caution_span(self, b) for b in boxes) if sp is not None]
        if not spans:
            return self
        cap = np.full(len(self.s), np.inf) if self.caution is None else self.caution.copy()
        for a, b in spans:
            cap[(self.s >= a) & (self.s <= b)] = CAUTION_SPEED
        return dataclasses.replace(self, caution=cap)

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
        s = np.minimum(np.maximum(s, 0.0), self.length_m)  # np.clip and np.stack: dearer than the interpolation
        out = np.empty(np.shape(s) + (2,))
        out[..., 0] = np.interp(s, self.s, self.waypoints[:, 0])
        out[..., 1] = np.interp(s, self.s, self.waypoints[:, 1])
        return out

    def heading_at(self, s: float) -> float:
        a, b = self.point_at(max(0.0, s - 0.5)), self.point_at(min(self.length_m, s + 0.5))
        return math.atan2(b[1] - a[1], b[0] - a[0])


def plan_route(net: RoadNetwork, start_xy, goal_xy, start_heading: float | None = None) -> Route:
    """The shortest route along lanes from the lane nearest ``start_xy`` to the lane nearest ``goal_xy``.

    Lanes an obstacle blocks are never used (the start's and the goal's lanes may be, away from the
    obstacle); a SimError names the obstacle when no other way exists or the route would still touch it.
    """
    sa, s0, _ = net.nearest_lane(float(start_xy[0]), float(start_xy[1]), start_heading)
    gb, s1, _ = net.nearest_lane(float(goal_xy[0]), float(goal_xy[1]))
    where = f"route from {_xy(start_xy)} to {_xy(goal_xy)}"
    g = net.graph
    free = net.free_graph(keep=(sa.id, gb.id))
    path = _lane_path(net, free, sa.id, gb.id, s1 > s0 + 2.0)
    if not path:
        blockers = sorted({net.conflicts(s.points)[0] for s in net.segments if s.blocked})
        if blockers and _connected(g, sa.id, gb.id):
            raise SimError(f"{where}: every way passes obstacle {', '.join(map(str, blockers))}, which leaves no room "
                           "to pass in its lane; move the route, or the obstacle to the curb")
        raise SimError(f"no {where}: the lanes are not connected")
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
    road = dense_lim[np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(dense_lim) - 1)]
    lim, zones = road, []
    for zone in net.layout.speed_zones:
        inside = zone.contains(wps)
        if inside.any():
            lim = np.where(inside, np.minimum(lim, zone.limit_kmh / 3.6), lim)
            zones.append(zone)
    hit = net.conflicts(wps)
    if hit is not None:
        o = next(o for o in net.layout.obstacles if o.id == hit[0])
        raise SimError(f"{where} passes through obstacle {o.id} at ({o.x:g}, {o.y:g}), which leaves no room in its "
                       "lane; move the start/goal off that lane or the obstacle to the curb")
    route = Route(wps, s, lim, list(path), zones=tuple(zones), road_limit=road)
    route.stops = _route_stops(net, route, path, s0)
    return route


def _lane_path(net: RoadNetwork, graph: nx.DiGraph, a: int, b: int, ahead: bool) -> list[int] | None:
    """The shortest lane path a -> b in ``graph`` (None if there is none); when b is a and the goal lies
    behind the start (``ahead`` False), round the block."""
    try:
        if a == b and ahead:
            return [a]
        if a != b:
            return nx.shortest_path(graph, a, b, weight="weight")
    except (nx.NetworkXNoPath, nx.NodeNotFound):
        return None
    best = None
    for c in graph.successors(a):
        try:
            p = nx.shortest_path(graph, c, b, weight="weight")
        except nx.NetworkXNoPath:
            continue
        cost = sum(net.segments[k].length for k in p)
        if best is None or cost < best[0]:
            best = (cost, [a, *p])
    return best[1] if best else None


def _xy(p) -> str:
    return f"({round(float(p[0]), 2):g}, {round(float(p[1]), 2):g})"


def _connected(g: nx.DiGraph, a: int, b: int) -> bool:
    return a == b or nx.has_path(g, a, b)


def corner_speed(points: np.ndarray, s: np.ndarray, lat_accel: float = CORNER_LAT_ACCEL) -> np.ndarray:
    """The speed (m/s) at each waypoint that keeps ``v^2 * curvature`` at ``lat_accel`` (inf on a straight); the
    curvature is the heading change over the waypoints either side, so a polyline's kinks count as the arc."""
    n = len(points)
    if n < 3:
        return np.full(n, np.inf)
    d = np.diff(points, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    ds = np.maximum(np.diff(s), 1e-9)
    k = np.zeros(n)
    k[1:-1] = np.abs(np.diff(heading)) / (0.5 * (ds[:-1] + ds[1:]))
    with np.errstate(divide="ignore"):
        v = np.sqrt(lat_accel / k)
    return np.maximum(v, CORNER_MIN_SPEED)


def caution_span(route: Route, box: Obstacle) -> tuple[float, float] | None:
    """The arc-length span (s0, s1) of ``route`` to drive at ``CAUTION_SPEED`` past one box, or None when it
    is too low or too far from the route to hide a walker stepping into it."""
    if box.height < CAUTION_MIN_HEIGHT_M:
        return None
    corners = footprint(box)
    # the nearest route waypoint of each corner: its arc length and its distance (1 m spacing: within 0.5 m)
    d = np.hypot(route.waypoints[None, :, 0] - corners[:, None, 0], route.waypoints[None, :, 1] - corners[:, None, 1])
    k = d.argmin(axis=1)
    if d[np.arange(4), k].min() > CAUTION_REACH_M + WAYPOINT_SPACING_M / 2:
        return None
    s_at = route.s[k]
    return float(s_at.min() - CAUTION_BEFORE_M), float(s_at.max() + CAUTION_AFTER_M)


def braking_profile(s: np.ndarray, limit: np.ndarray, decel: float = LIMIT_DECEL,
                    lead: float = LIMIT_LEAD_M) -> np.ndarray:
    """The most speed (m/s) allowed at each arc length ``s``: ``limit`` there, lowered ahead of a lower limit
    so that braking at ``decel`` meets it ``lead`` metres early (what a scooter's firmware does before a
    geofenced slow zone)."""
    cap = np.array(limit, dtype=float)
    for i in range(len(s) - 2, -1, -1):  # backwards: v^2 = v_next^2 + 2 a ds
        cap[i] = min(cap[i], math.sqrt(cap[i + 1] ** 2 + 2 * decel * (s[i + 1] - s[i])))
    ahead = np.interp(s + lead, s, cap)
    k = np.searchsorted(s, s + lead, side="right")  # every waypoint within the lead keeps its own limit
    window = np.array([limit[i:max(j, i + 1)].min() for i, j in enumerate(k)])
    return np.minimum.reduce([cap, ahead, window])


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
    return sorted(stops, key=lambda r: r.s)


class LocalPlanner:
    """Tracks the scooter along its route: arc-length progress, signed lateral offset, the next waypoints."""

    def __init__(self, route: Route, n_waypoints: int = 10, spacing: float = LOOKAHEAD_SPACING_M):
        self.route = route
        self.n = n_waypoints
        self.spacing = spacing
        self._i = 0
        self._s = 0.0
        self._ahead = spacing * np.arange(n_waypoints + 1)
        self._pieces = piece_columns(route.waypoints[:-1], route.waypoints[1:])  # once: project runs every step

    def project(self, x: float, y: float) -> tuple[float, float]:
        """(arc length s, signed lateral offset, + = left of the route) of the nearest route point,
        searched in a window around the last one so that a route crossing itself does not jump."""
        r = self.route
        lo, hi = max(0, self._i - 5), min(len(r.s) - 1, self._i + 40)
        if hi <= lo:
            lo, hi = len(r.s) - 2, len(r.s) - 1
        window = tuple(c[lo:hi] for c in self._pieces)
        t, d = onto_pieces(window, x, y)
        ax, ay, abx, aby, L2 = window
        k = int(d.argmin())
        self._i = lo + k
        s = float(r.s[lo + k] + t[k] * math.sqrt(L2[k]))
        self._s = s
        cross = abx[k] * (y - ay[k]) - aby[k] * (x - ax[k])
        return s, float(math.copysign(d[k], cross))

    def speed_limit(self) -> float:
        """The speed (m/s) the controller allows where the scooter was last projected: the limit in force
        there, lowered ahead of a slow zone so that the scooter enters it at the zone's limit. The lower of the
        waypoints either side, not a blend: leaving a zone, the cap stays at its limit until the first waypoint
        outside it (a blend rose to 14 km/h while the scooter was still in a 6 km/h zone)."""
        r = self.route
        i = min(max(int(np.searchsorted(r.s, self._s, side="right")) - 1, 0), len(r.s) - 1)
        return float(min(r.speed_cap[i], r.speed_cap[min(i + 1, len(r.s) - 1)]))

    def limit_in_force(self, x: float, y: float) -> float:
        """The legal limit (m/s) at (x, y): the road's where the scooter was last projected, or the lowest limit
        of the slow zones that hold the point."""
        r = self.route
        limit = float(r.road_limit[min(int(np.searchsorted(r.s, self._s, side="right")) - 1, len(r.s) - 1)])
        for zone in r.zones:
            if zone.limit_kmh / 3.6 < limit and zone.contains_point(x, y):
                limit = zone.limit_kmh / 3.6
        return limit

    def waypoints(self, s: float) -> np.ndarray:
        """The route point under the scooter followed by the next ``n`` waypoints, (n+1) x 2."""
        return self.route.point_at(s + self._ahead)
