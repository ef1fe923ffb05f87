"""Lane geometry and the directed lane graph (networkx) derived from a town layout.

Each road has one lane per direction, offset half a lane to the right of its direction of travel
and cut back where it enters a node's junction area. Inside a junction, connectors (quadratic
Bezier curves) join every incoming lane to every outgoing lane of another road; a dead end gets a
U-turn. Lanes and connectors are the graph's nodes; an edge a->b means b may follow a.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import networkx as nx
import numpy as np

from ..errors import SimError
from .layout import TownLayout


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
    blocked: bool = False  # an obstacle stands in this lane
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

    def __init__(self, layout: TownLayout):
        self.layout = layout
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
        self._mark_blocked()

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
        self._ra, self._rb, self._rhw = np.concatenate(a), np.concatenate(b), np.concatenate(hw)
        self._junction_xy = np.array([[nodes[n].x, nodes[n].y] for n in nodes if deg[n] >= 2]).reshape(-1, 2)
        self._junction_r = np.array([self.node_radius[n] * math.sqrt(2) for n in nodes if deg[n] >= 2])
        lanes_a = [s.points[:-1] for s in self.lanes]
        self._la = np.concatenate(lanes_a)
        self._lb = np.concatenate([s.points[1:] for s in self.lanes])
        self._lseg = np.concatenate([np.full(len(p), s.id) for p, s in zip(lanes_a, self.lanes)])
        self._lcum = np.concatenate([s.cum[:-1] for s in self.lanes])

    def _mark_blocked(self) -> None:
        for o in self.layout.obstacles:
            for s in self.lanes:
                dist, _ = _point_polyline(np.array([o.x, o.y]), s.points)
                if dist < s.lane_width / 2 + o.width / 2 - 0.2:
                    s.blocked = True

    # ---- queries ---------------------------------------------------------------------------
    def is_strongly_connected(self) -> bool:
        return nx.is_strongly_connected(self.graph)

    def free_graph(self, keep: tuple[int, ...] = ()) -> nx.DiGraph:
        """The lane graph without obstacle-blocked lanes (and the connectors into and out of them),
        except the segments in ``keep``."""
        g = self.graph
        drop = {s.id for s in self.lanes if s.blocked and s.id not in keep}
        for b in list(drop):
            drop.update(c for c in (*g.predecessors(b), *g.successors(b)) if c not in keep)
        return g.subgraph([n for n in g.nodes if n not in drop])

    def is_routable(self) -> bool:
        """Every lane reachable from every other without passing an obstacle."""
        return nx.is_strongly_connected(self.free_graph())

    def on_road(self, x: float, y: float) -> bool:
        """True when (x, y) lies on a road's carriageway or inside a junction area (sidewalks are off-road)."""
        p = np.array([x, y])
        if len(self._junction_r) and np.any(np.hypot(*(self._junction_xy - p).T) <= self._junction_r):
            return True
        ab = self._rb - self._ra
        t = np.clip(np.einsum("ij,ij->i", p - self._ra, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
        d = np.hypot(*(self._ra + t[:, None] * ab - p).T)
        return bool(np.any(d <= self._rhw))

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


def _point_polyline(p: np.ndarray, pts: np.ndarray) -> tuple[float, float]:
    """(distance, arc length of the nearest point) from ``p`` to polyline ``pts``."""
    a, b = pts[:-1], pts[1:]
    ab = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / L2, 0, 1)
    d = np.hypot(*(a + t[:, None] * ab - p).T)
    i = int(np.argmin(d))
    cum = np.concatenate([[0.0], np.cumsum(np.sqrt(L2))])
    return float(d[i]), float(cum[i] + t[i] * math.sqrt(L2[i]))
