"""Lane geometry and the directed lane graph (networkx) derived from a town layout.

Each road has one lane per direction, offset half a lane to the right of its direction of travel
and cut back where it enters a node's junction area. Inside a junction, connectors (quadratic
Bezier curves) join every incoming lane to every outgoing lane of another road; a dead end gets a
U-turn. Lanes and connectors are the graph's nodes; an edge a->b means b may follow a.

Obstacles are judged by one rule, ``corridor_hits``: a line the scooter follows conflicts with an
obstacle where the corridor around it (the scooter's half width plus a margin, each side) overlaps the
obstacle's oriented footprint. A lane with an obstacle in it gets a passing line that swings aside
within the lane (a parked car at the curb leaves room); the lane is blocked only when even that
line's corridor still touches a footprint, and a route is refused if its own corridor does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import networkx as nx
import numpy as np

from ..errors import SimError
from .layout import Obstacle, TownLayout
from .scooter import ScooterSpec

#: Added to the scooter's half width (its rear axle, 0.21 m) on each side of the line it follows: the
#: discrete steering tracks a straight lane within about 0.25 m, and a rider's elbows stand out past the deck.
CORRIDOR_MARGIN_M = 0.4
#: A passing line moves sideways over this distance (a cosine ramp), about 1 m in 8 m: at most 11 degrees off
#: the lane, which the expert follows at full speed.
PASS_TAPER_M = 8.0
#: It is fully aside this far before and after the footprint, and this much further out than the corridor needs,
#: so that the route resampled every metre still clears it.
PASS_HOLD_M = 1.0
PASS_SLACK_M = 0.05
#: Where the lane has room, a passing line keeps this far from a parked car (1 m: cycling guidance's door
#: zone), with the scooter's body still 0.1 m inside its lane. The corridor's own 0.61 m put the scooter's
#: side 0.4 m from the car, inside the 15-degree cones of the safety filter's side beams: behind the filter
#: the scooter stopped beside 5 of 30 parked-car passes and never went on.
PASS_CLEARANCE_M = 1.0
BODY_IN_LANE_M = 0.1


@dataclass
class Segment:
    """A lane (along a road) or a connector (through a junction); ``points`` is its centreline."""

    id: int
    kind: str  # "lane" | "connector"
    points: np.ndarray  # K x 2
    road: int  # the road a lane belongs to; for a connector, the road it leaves onto
    from_node: int
    to_node: int
    speed_limit: float  # m/s
    lane_width: float
    stop_control: tuple[str, int] | None = None  # ("light"|"stop_sign", id) at a lane's end
    blocked: bool = False  # an obstacle leaves no room to pass (see corridor_hits)
    cum: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        d = np.hypot(*np.diff(self.points, axis=0).T)
        self.cum = np.concatenate([[0.0], np.cumsum(d)])

    @property
    def length(self) -> float:
        return float(self.cum[-1])


@dataclass(frozen=True)
class StopLine:
    """Where a lane meets a controlled junction: the scooter must stop before (x, y) travelling along heading."""

    x: float
    y: float
    heading: float
    half_width: float
    kind: str  # "light" | "stop_sign"
    ref: int  # traffic light or stop sign id
    segment: int


def _polyline_offset(points: np.ndarray, offset: float) -> np.ndarray:
    """Offset a polyline sideways (positive = to the right of travel) using per-vertex mitred normals."""
    d = np.diff(points, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tang = np.vstack([d[:1], d[:-1] + d[1:], d[-1:]])
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    right = np.stack([tang[:, 1], -tang[:, 0]], axis=1)
    return points + offset * right


def _trim(points: np.ndarray, a: float, b: float) -> np.ndarray:
    """The part of a polyline between arc lengths ``a`` from its start and ``b`` from its end."""
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    total = cum[-1]
    if a + b >= total - 0.5:
        raise SimError(f"a road of {total:.1f} m is too short for its junctions (needs > {a + b + 0.5:.1f} m)")
    s = np.concatenate([[a], cum[(cum > a) & (cum < total - b)], [total - b]])
    return np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], axis=1)


def _bezier(p0: np.ndarray, h0: np.ndarray, p1: np.ndarray, h1: np.ndarray, n: int = 12) -> np.ndarray:
    """A quadratic Bezier from p0 (leaving along h0) to p1 (arriving along h1).

    The control point is where the two tangents meet."""
    det = h0[0] * (-h1[1]) - h0[1] * (-h1[0])
    if abs(det) < 1e-6:  # straight on (or a U-turn): a line, or a loop through a point ahead
        if float(np.dot(h0, h1)) > 0:
            ctrl = (p0 + p1) / 2
        else:
            ctrl = (p0 + p1) / 2 + h0 * (np.linalg.norm(p1 - p0) * 0.9 + 1.0)
    else:
        rhs = p1 - p0
        t = (rhs[0] * (-h1[1]) - rhs[1] * (-h1[0])) / det
        ctrl = p0 + t * h0
    u = np.linspace(0, 1, n)[:, None]
    return (1 - u) ** 2 * p0 + 2 * (1 - u) * u * ctrl + u**2 * p1


class RoadNetwork:
    """Lanes, connectors, stop lines and the lane graph of a layout, plus the geometry queries on them."""

    def __init__(self, layout: TownLayout, scooter: ScooterSpec = ScooterSpec()):
        self.layout = layout
        self.corridor_m = corridor_half_width(scooter)
        self.footprints = [footprint(o) for o in layout.obstacles]
        nodes = {n.id: n for n in layout.nodes}
        deg: dict[int, int] = {n: 0 for n in nodes}
        width_at: dict[int, float] = {n: 0.0 for n in nodes}
        for r in layout.roads:
            for e in (r.start, r.end):
                deg[e] += 1
                width_at[e] = max(width_at[e], r.width)
        # Junction area half-size: lanes stop here; a dead end only needs room for its U-turn.
        self.node_radius = {n: (width_at[n] / 2 + 1.5 if deg[n] >= 2 else width_at[n] / 2) for n in nodes}
        self.node_degree = deg
        lights = {(t.junction, t.road): t.id for t in layout.traffic_lights}
        signs = {(s.junction, s.road): s.id for s in layout.stop_signs}

        self.segments: list[Segment] = []
        incoming: dict[int, list[int]] = {n: [] for n in nodes}
        outgoing: dict[int, list[int]] = {n: [] for n in nodes}
        for r in layout.roads:
            centre = np.asarray(r.points, dtype=float)
            lw = r.width / 2
            for pts, a, b in ((centre, r.start, r.end), (centre[::-1].copy(), r.end, r.start)):
                lane = _trim(_polyline_offset(pts, lw / 2), self.node_radius[a], self.node_radius[b])
                control = None
                if (b, r.id) in lights:
                    control = ("light", lights[(b, r.id)])
                elif (b, r.id) in signs:
                    control = ("stop_sign", signs[(b, r.id)])
                seg = Segment(len(self.segments), "lane", lane, r.id, a, b, r.speed_limit_kmh / 3.6, lw, control)
                self.segments.append(seg)
                outgoing[a].append(seg.id)
                incoming[b].append(seg.id)
        self.lanes = list(self.segments)
        for s in self.lanes:  # before the connectors and stop lines, which start from the lanes' ends
            s.points = passing_line(s.points, s.lane_width, self.footprints, self.corridor_m)
            s.cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(s.points, axis=0).T))])

        g = nx.DiGraph()
        g.add_nodes_from(s.id for s in self.segments)
        for n in nodes:
            for i in incoming[n]:
                lin = self.segments[i]
                for o in outgoing[n]:
                    lout = self.segments[o]
                    if lout.road == lin.road and deg[n] > 1:
                        continue  # no U-turns except at dead ends
                    p0, p1 = lin.points[-1], lout.points[0]
                    h0 = lin.points[-1] - lin.points[-2]
                    h1 = lout.points[1] - lout.points[0]
                    pts = _bezier(p0, h0 / np.linalg.norm(h0), p1, h1 / np.linalg.norm(h1))
                    con = Segment(
                        len(self.segments),
                        "connector",
                        pts,
                        lout.road,
                        n,
                        n,
                        min(lin.speed_limit, lout.speed_limit),
                        min(lin.lane_width, lout.lane_width),
                    )
                    self.segments.append(con)
                    g.add_edge(i, con.id, weight=con.length)
                    g.add_edge(con.id, o, weight=lout.length)
        self.graph = g
        for s in self.segments:
            s.blocked = self.conflicts(s.points) is not None

        self.stop_lines: list[StopLine] = []
        for s in self.lanes:
            if s.stop_control is not None:
                d = s.points[-1] - s.points[-2]
                self.stop_lines.append(
                    StopLine(
                        float(s.points[-1][0]),
                        float(s.points[-1][1]),
                        math.atan2(d[1], d[0]),
                        s.lane_width / 2,
                        s.stop_control[0],
                        s.stop_control[1],
                        s.id,
                    )
                )
        # Flat arrays of road centreline pieces for the vectorised on-road test.
        a, b, hw = [], [], []
        for r in layout.roads:
            pts = np.asarray(r.points, dtype=float)
            a.append(pts[:-1])
            b.append(pts[1:])
            hw.append(np.full(len(pts) - 1, r.width / 2))
        self._road_pieces, self._rhw = piece_columns(np.concatenate(a), np.concatenate(b)), np.concatenate(hw)
        self._junction_xy = np.array([[nodes[n].x, nodes[n].y] for n in nodes if deg[n] >= 2]).reshape(-1, 2)
        self._junction_r = np.array([self.node_radius[n] * math.sqrt(2) for n in nodes if deg[n] >= 2])
        self._jx, self._jy = self._junction_xy[:, 0].copy(), self._junction_xy[:, 1].copy()
        lanes_a = [s.points[:-1] for s in self.lanes]
        self._la = np.concatenate(lanes_a)
        self._lb = np.concatenate([s.points[1:] for s in self.lanes])
        self._lseg = np.concatenate([np.full(len(p), s.id) for p, s in zip(lanes_a, self.lanes)])
        self._lcum = np.concatenate([s.cum[:-1] for s in self.lanes])

    def conflicts(self, line: np.ndarray) -> tuple[int, int] | None:
        """(obstacle id, index of the first piece of ``line`` it touches) of the first obstacle whose footprint
        the scooter's corridor along ``line`` overlaps, or None: the test of a lane and of a route alike."""
        for o, box in zip(self.layout.obstacles, self.footprints):
            hit = np.flatnonzero(corridor_hits(line, box, self.corridor_m))
            if len(hit):
                return o.id, int(hit[0])
        return None

    # ---- queries ---------------------------------------------------------------------------
    def is_strongly_connected(self) -> bool:
        return nx.is_strongly_connected(self.graph)

    def free_graph(self, keep: tuple[int, ...] = ()) -> nx.DiGraph:
        """The lane graph without obstacle-blocked segments (and the connectors into and out of a blocked
        lane), except the segments in ``keep``."""
        g = self.graph
        drop = {s.id for s in self.segments if s.blocked and s.id not in keep}
        for b in [d for d in drop if self.segments[d].kind == "lane"]:
            drop.update(c for c in (*g.predecessors(b), *g.successors(b)) if c not in keep)
        return g.subgraph([n for n in g.nodes if n not in drop])

    def is_routable(self) -> bool:
        """Every lane reachable from every other without passing an obstacle."""
        return nx.is_strongly_connected(self.free_graph())

    def on_road(self, x: float, y: float) -> bool:
        """True when (x, y) lies on a road's carriageway or inside a junction area (sidewalks are off-road)."""
        if len(self._junction_r) and (np.hypot(self._jx - x, self._jy - y) <= self._junction_r).any():
            return True
        return bool((onto_pieces(self._road_pieces, x, y)[1] <= self._rhw).any())

    def nearest_lane(self, x: float, y: float, heading: float | None = None) -> tuple[Segment, float, float]:
        """(lane, arc length along it, distance) of the lane nearest (x, y); with ``heading``, lanes
        pointing the other way are passed over, so a point is put on its own side of the road."""
        p = np.array([x, y])
        ab = self._lb - self._la
        L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
        t = np.clip(np.einsum("ij,ij->i", p - self._la, ab) / L2, 0, 1)
        d = np.hypot(*(self._la + t[:, None] * ab - p).T)
        if heading is not None:
            h = np.array([math.cos(heading), math.sin(heading)])
            against = (ab @ h) < 0
            d = d + against * 1e3
        i = int(np.argmin(d))
        seg = self.segments[int(self._lseg[i])]
        return seg, float(self._lcum[i] + t[i] * math.sqrt(L2[i])), float(d[i])


# ---- a point against many polyline pieces (every control step: the on-road test, the planner) ----------


def piece_columns(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, ...]:
    """The pieces a[i] -> b[i] (N x 2 each) as columns (ax, ay, abx, aby, squared length floored at 1e-12), worked
    out once for ``onto_pieces``: per query, np.stack and np.einsum over (N, 2) arrays cost more than the
    arithmetic. Slices of every column (``c[lo:hi]``) are the pieces lo..hi."""
    ab = b - a
    return (a[:, 0].copy(), a[:, 1].copy(), ab[:, 0].copy(), ab[:, 1].copy(),
            np.maximum(ab[:, 0] * ab[:, 0] + ab[:, 1] * ab[:, 1], 1e-12))


def onto_pieces(pieces: tuple[np.ndarray, ...], x: float, y: float) -> tuple[np.ndarray, np.ndarray]:
    """(t, distance) of (x, y) to each of ``piece_columns``' pieces: t in [0, 1] along the piece to the nearest
    point, and the distance to that point."""
    ax, ay, abx, aby, ab2 = pieces
    t = np.minimum(np.maximum(((x - ax) * abx + (y - ay) * aby) / ab2, 0.0), 1.0)  # np.clip's dispatch costs more
    return t, np.hypot(ax + t * abx - x, ay + t * aby - y)


# ---- obstacles against the scooter's corridor ----------------------------------------------------


def corridor_half_width(spec: ScooterSpec = ScooterSpec()) -> float:
    """Half the width the scooter needs along the line it follows: its widest part plus the margin."""
    return max(spec.deck_width, spec.rear_track) / 2 + CORRIDOR_MARGIN_M


def footprint(o: Obstacle) -> np.ndarray:
    """The obstacle's ground footprint: its four corners (4 x 2), counter-clockwise."""
    c, s = math.cos(o.yaw), math.sin(o.yaw)
    hl, hw = o.length / 2, o.width / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return np.array([o.x, o.y]) + local @ np.array([[c, s], [-s, c]])


def _point_segment_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    q = a + t[..., None] * ab - p
    return np.hypot(q[..., 0], q[..., 1])


def _turn(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Sign of the turn p -> q -> r (+1 left, -1 right, 0 straight)."""
    (px, py), (qx, qy), (rx, ry) = (p[..., 0], p[..., 1]), (q[..., 0], q[..., 1]), (r[..., 0], r[..., 1])
    return np.sign((qx - px) * (ry - py) - (qy - py) * (rx - px))


def corridor_hits(line: np.ndarray, box: np.ndarray, half_width: float) -> np.ndarray:
    """For each piece of polyline ``line`` (K x 2, so K-1 pieces), whether the corridor ``half_width`` either
    side of it overlaps the convex footprint ``box`` (its corners, counter-clockwise): the one rule that
    decides both whether an obstacle blocks a lane and whether it stands on a route."""
    hits = np.zeros(len(line) - 1, bool)
    lo, hi = box.min(axis=0) - half_width, box.max(axis=0) + half_width
    near = ((np.minimum(line[:-1], line[1:]) <= hi) & (np.maximum(line[:-1], line[1:]) >= lo)).all(axis=1)
    if not near.any():  # most pieces of most lines are nowhere near the box
        return hits
    a, b = line[:-1][near][:, None, :], line[1:][near][:, None, :]  # pieces n x 1 x 2
    e0, e1 = box[None, :, :], np.roll(box, -1, axis=0)[None, :, :]  # footprint edges 1 x 4 x 2
    d = np.minimum.reduce([
        _point_segment_dist(a, e0, e1), _point_segment_dist(b, e0, e1),
        _point_segment_dist(e0, a, b), _point_segment_dist(e1, a, b),
    ]).min(axis=1)
    crossing = ((_turn(a, b, e0) * _turn(a, b, e1) < 0) & (_turn(e0, e1, a) * _turn(e0, e1, b) < 0)).any(axis=1)
    inside = (_turn(e0, e1, a) >= 0).all(axis=1)  # a piece's start inside the (convex, ccw) box
    hits[near] = (d < half_width) | crossing | inside
    return hits


def _frame(points: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length along ``points`` and signed lateral offset (+ = left of travel) of each point of ``q``."""
    a, b = points[:-1], points[1:]
    ab = b - a
    L = np.hypot(*ab.T)
    cum = np.concatenate([[0.0], np.cumsum(L)])
    t = np.clip(np.einsum("qkj,kj->qk", q[:, None, :] - a[None], ab) / np.maximum(L * L, 1e-12), 0, 1)
    near = a[None] + t[..., None] * ab[None]
    k = np.argmin(np.hypot(*np.moveaxis(near - q[:, None, :], -1, 0)), axis=1)
    i = np.arange(len(q))
    rel = q - near[i, k]
    cross = ab[k, 0] * rel[:, 1] - ab[k, 1] * rel[:, 0]
    return cum[k] + t[i, k] * L[k], np.copysign(np.hypot(*rel.T), cross)


def passing_line(points: np.ndarray, lane_width: float, boxes: list[np.ndarray], half_width: float) -> np.ndarray:
    """The line the scooter follows along a lane: its centreline, swung aside (within the lane, on the side
    that needs the smaller swing) around each footprint its corridor would touch. Returned unchanged where
    nothing is in the way; where no swing keeps the corridor inside the lane and clear of the footprint, the
    line stays on the centreline and ``corridor_hits`` finds the lane blocked."""
    in_way = [box for box in boxes if corridor_hits(points, box, half_width).any()]
    if not in_way:
        return points
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    total = cum[-1]
    s = np.union1d(cum, np.linspace(0.0, total, max(2, int(total / 0.5) + 1)))
    offset = np.zeros_like(s)
    edge = lane_width / 2 - half_width  # the farthest the line may swing and keep the corridor in the lane
    for box in in_way:
        # the footprint's outline, densified so that its extent in the lane's frame holds on a curved lane
        u = np.linspace(0.0, 1.0, 9)[:-1, None]
        outline = np.concatenate([p + u * (q - p) for p, q in zip(box, np.roll(box, -1, axis=0))])
        bs, bd = _frame(points, outline)
        body_edge = lane_width / 2 - (half_width - CORRIDOR_MARGIN_M) - BODY_IN_LANE_M
        for clearance, limit in ((max(half_width, PASS_CLEARANCE_M), body_edge), (half_width, edge)):
            left, right = bd.max() + clearance + PASS_SLACK_M, bd.min() - clearance - PASS_SLACK_M
            options = [o for o in (left, right) if abs(o) <= limit]
            if options:  # the door zone where the lane has room for it, else the corridor alone
                break
        if not options:
            continue
        o = min(options, key=abs)
        lo, hi = bs.min() - PASS_HOLD_M, bs.max() + PASS_HOLD_M
        ramp = np.clip(np.minimum(s - (lo - PASS_TAPER_M), (hi + PASS_TAPER_M) - s) / PASS_TAPER_M, 0.0, 1.0)
        w = o * (1 - np.cos(np.pi * ramp)) / 2
        offset = np.where(np.abs(w) > np.abs(offset), w, offset)
    offset *= np.clip(np.minimum(s, total - s) / 2.0, 0.0, 1.0)  # the lane's ends stay where the junctions meet them
    x, y = np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])
    seg = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(points) - 2)
    d = points[seg + 1] - points[seg]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    out = np.stack([x - offset * d[:, 1], y + offset * d[:, 0]], axis=1)
    keep = np.concatenate([[True], np.hypot(*np.diff(out, axis=0).T) > 1e-6])
    return out[keep]


def point_polyline(p: np.ndarray, pts: np.ndarray) -> tuple[float, float]:
    """(distance, arc length of the nearest point) from ``p`` to polyline ``pts``."""
    a, b = pts[:-1], pts[1:]
    ab = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / L2, 0, 1)
    d = np.hypot(*(a + t[:, None] * ab - p).T)
    i = int(np.argmin(d))
    cum = np.concatenate([[0.0], np.cumsum(np.sqrt(L2))])
    return float(d[i]), float(cum[i] + t[i] * math.sqrt(L2[i]))
