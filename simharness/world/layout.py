"""The town layout: plain dataclasses and their JSON file, written by the generator and by users alike.

A layout is the whole map: nodes (junctions, corners, dead ends), roads between nodes (centreline
polylines, width, speed limit; one lane each way, driving on the right), traffic lights and stop
signs on a road's approach to a junction, static obstacles and buildings (boxes), and slow zones (polygons
where a lower speed limit holds, whatever the road's: shared pedestrian areas, school streets). Everything the
closed-loop report needs to draw the town top-down is here; lane geometry is derived in ``roads``.

The file is strict: ``format_version`` (the key every edgebc file format uses; files written with the
older ``version`` key still load) must be one this code reads, and an unknown top-level key is an
error, so a misspelt ``stop_sings`` cannot load as a town without stop signs. Version 2 added
``speed_zones`` and ``crosswalks``; a version-1 file reads as a town without them. Traffic lights on
crossing approaches of one junction must never be green or yellow at the same time.
"""
from __future__ import annotations

import difflib
import math
import os
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from edgebc.runtime.atomic import atomic_write_json
from edgebc.runtime.limits import check_finite
from edgebc.runtime.versioned import VERSION_KEY, check_format, parse_object, read_bytes

from ..errors import SimError

FORMAT = "edgebc.town"
FORMAT_VERSION = 2
#: Every version this code reads.
READ_VERSIONS = (1, 2)
#: Top-level keys of a layout file (``junctions`` is written for readers and ignored on load).
KEYS = frozenset({"format", "format_version", "params", "sidewalk_m", "nodes", "roads", "traffic_lights",
                  "stop_signs", "obstacles", "buildings", "junctions", "speed_zones", "crosswalks"})
#: Slow-zone kinds: a shared pedestrian area (walking pace) and a school street.
ZONE_KINDS = ("shared", "school")
LEGACY_VERSION_KEY = "version"
FIX = "see edgebc.simharness.world.layout for the format (TownLayout.save writes it)"


@dataclass(frozen=True)
class Node:
    id: int
    x: float
    y: float


@dataclass(frozen=True)
class Road:
    """A two-way road from node ``start`` to node ``end``; ``points`` is the centreline, endpoints at the nodes."""

    id: int
    start: int
    end: int
    points: tuple[tuple[float, float], ...]
    width: float = 7.0  # both lanes; sidewalks lie outside it
    speed_limit_kmh: float = 30.0

    def outward(self, node_id: int) -> tuple[float, float]:
        """Unit direction of the road as it leaves node ``node_id`` (one of its ends)."""
        p = self.points
        (x0, y0), (x1, y1) = (p[0], p[1]) if self.start == node_id else (p[-1], p[-2])
        d = math.hypot(x1 - x0, y1 - y0) or 1.0
        return (x1 - x0) / d, (y1 - y0) / d


@dataclass(frozen=True)
class TrafficLight:
    """The light on ``road``'s approach to ``junction``: green, then yellow, then red, repeating from ``offset_s``."""

    id: int
    junction: int
    road: int
    green_s: float = 10.0
    yellow_s: float = 3.0
    red_s: float = 15.0
    offset_s: float = 0.0

    @property
    def cycle_s(self) -> float:
        return self.green_s + self.yellow_s + self.red_s

    def state(self, t: float) -> str:
        """'green', 'yellow' or 'red' at simulation time ``t``."""
        ph = (t + self.offset_s) % self.cycle_s
        if ph < self.green_s:
            return "green"
        return "yellow" if ph < self.green_s + self.yellow_s else "red"


@dataclass(frozen=True)
class StopSign:
    id: int
    junction: int
    road: int


@dataclass(frozen=True)
class Obstacle:
    """A static box (a parked car or skip) standing in a lane."""

    id: int
    x: float
    y: float
    yaw: float = 0.0
    length: float = 2.0
    width: float = 1.6
    height: float = 1.2


@dataclass(frozen=True)
class SpeedZone:
    """A slow zone: inside ``polygon`` ((x, y) corners, either winding) the limit is ``limit_kmh``, below the
    road's; ``kind`` is "shared" (a shared pedestrian area) or "school" (a school street)."""

    id: int
    kind: str
    polygon: tuple[tuple[float, float], ...]
    limit_kmh: float

    def contains(self, points) -> np.ndarray:
        """For each (x, y) of ``points`` (N x 2), whether it lies inside the zone."""
        xy = np.asarray(points, dtype=float).reshape(-1, 2)
        lo, hi, path = self._shape
        inside = np.zeros(len(xy), bool)
        near = ((xy >= lo) & (xy <= hi)).all(axis=1)
        if near.any():
            inside[near] = path.contains_points(xy[near])
        return inside

    def contains_point(self, x: float, y: float) -> bool:
        """Whether (x, y) lies inside the zone (the env asks every step: a bounding-box test first)."""
        lo, hi, path = self._shape
        return bool(lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and path.contains_point((x, y)))

    @cached_property
    def _shape(self):
        from matplotlib.path import Path as PolygonPath

        pts = np.asarray(self.polygon, dtype=float)
        return pts.min(axis=0), pts.max(axis=0), PolygonPath(pts)


@dataclass(frozen=True)
class Crosswalk:
    """A zebra across ``road`` near ``junction``: centre (x, y), ``yaw`` the direction of walking,
    ``length`` across the road (its width), ``width`` along it."""

    id: int
    road: int
    junction: int
    x: float
    y: float
    yaw: float
    length: float = 7.0
    width: float = 3.0


@dataclass(frozen=True)
class Building:
    x: float
    y: float
    sx: float
    sy: float
    height: float = 10.0
    yaw: float = 0.0


@dataclass(frozen=True)
class TownLayout:
    nodes: tuple[Node, ...]
    roads: tuple[Road, ...]
    traffic_lights: tuple[TrafficLight, ...] = ()
    stop_signs: tuple[StopSign, ...] = ()
    obstacles: tuple[Obstacle, ...] = ()
    buildings: tuple[Building, ...] = ()
    sidewalk_m: float = 2.0
    params: dict = field(default_factory=dict, compare=False, hash=False)  # how it was made (seed, scale, ...)
    speed_zones: tuple[SpeedZone, ...] = ()
    crosswalks: tuple[Crosswalk, ...] = ()

    def __post_init__(self) -> None:
        validate(self)

    # ---- derived views -------------------------------------------------------------------
    def node(self, node_id: int) -> Node:
        return self._nodes[node_id]

    @property
    def _nodes(self) -> dict[int, Node]:
        return {n.id: n for n in self.nodes}

    def degree(self, node_id: int) -> int:
        return sum((r.start == node_id) + (r.end == node_id) for r in self.roads)

    @property
    def junctions(self) -> list[Node]:
        """Nodes where three or more roads meet (T and four-way junctions)."""
        return [n for n in self.nodes if self.degree(n.id) >= 3]

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        xs = [x for r in self.roads for x, _ in r.points]
        ys = [y for r in self.roads for _, y in r.points]
        return min(xs), min(ys), max(xs), max(ys)

    # ---- file format ---------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = {"format": FORMAT, VERSION_KEY: FORMAT_VERSION, "params": self.params, "sidewalk_m": self.sidewalk_m}
        for key in ("nodes", "roads", "traffic_lights", "stop_signs", "obstacles", "buildings", "speed_zones",
                    "crosswalks"):
            d[key] = [asdict(o) for o in getattr(self, key)]
        d["junctions"] = [n.id for n in self.junctions]  # informational; derived from road degrees
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = "layout") -> "TownLayout":
        if not isinstance(d, dict) or d.get("format", FORMAT) != FORMAT:
            raise SimError(f"{source}: not an edgebc town layout (format must be {FORMAT!r})")
        _check_header(d, source)
        try:
            return cls(
                nodes=tuple(Node(int(n["id"]), float(n["x"]), float(n["y"])) for n in d["nodes"]),
                roads=tuple(
                    Road(
                        int(r["id"]),
                        int(r["start"]),
                        int(r["end"]),
                        tuple((float(x), float(y)) for x, y in r["points"]),
                        float(r.get("width", 7.0)),
                        float(r.get("speed_limit_kmh", 30.0)),
                    )
                    for r in d["roads"]
                ),
                traffic_lights=tuple(TrafficLight(**{k: v for k, v in t.items()}) for t in d.get("traffic_lights", [])),
                stop_signs=tuple(StopSign(**s) for s in d.get("stop_signs", [])),
                obstacles=tuple(Obstacle(**o) for o in d.get("obstacles", [])),
                buildings=tuple(Building(**b) for b in d.get("buildings", [])),
                sidewalk_m=float(d.get("sidewalk_m", 2.0)),
                crosswalks=tuple(Crosswalk(**c) for c in d.get("crosswalks", [])),
                params=dict(d.get("params", {})),
                speed_zones=tuple(_speed_zone(z) for z in d.get("speed_zones", [])),
            )
        except SimError as e:
            raise SimError(f"{source}: {e}") from None
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            # one line whatever the file holds: a key with a newline in it reaches the message through the TypeError
            why = " ".join(f"{type(e).__name__}: {e}".split())
            raise SimError(f"{source}: malformed layout ({why}); see edgebc.simharness.world.layout") from None

    def save(self, path: str | os.PathLike) -> Path:
        return atomic_write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TownLayout":
        path = Path(path)
        if not path.exists():
            raise SimError(f"town layout not found: {path}")
        d = parse_object(read_bytes(path, error=SimError, fix=FIX), path, error=SimError, fix=FIX)
        return cls.from_dict(d, source=str(path))


def _check_header(d: dict, source: str) -> None:
    """edgebc's one format/version check (``runtime.versioned``), then unknown top-level keys, each one line.
    A hand-written layout may leave out format and version (it is read as the current one), and one written
    before the key was renamed says ``version``."""
    if VERSION_KEY in d and LEGACY_VERSION_KEY in d:
        raise SimError(f"{source}: give {VERSION_KEY} only ({LEGACY_VERSION_KEY} is its old name)")
    version = d.get(VERSION_KEY, d.get(LEGACY_VERSION_KEY, FORMAT_VERSION))
    header = {"format": d.get("format", FORMAT), VERSION_KEY: version}
    check_format(header, source, format=FORMAT, versions=READ_VERSIONS, error=SimError, fix=FIX)
    for key in sorted(set(d) - KEYS - {LEGACY_VERSION_KEY}):
        near = difflib.get_close_matches(key, sorted(KEYS), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise SimError(f"{source}: unknown key {key!r}{hint}; known keys: {', '.join(sorted(KEYS))}")


def _speed_zone(z: dict) -> SpeedZone:
    if not isinstance(z, dict):
        raise TypeError(f"a speed zone must be an object, got {type(z).__name__}")
    unknown = set(z) - set(SpeedZone.__dataclass_fields__)
    if unknown:
        raise KeyError(f"unknown speed zone key(s) {', '.join(sorted(unknown))}")
    poly = z["polygon"]
    if not isinstance(poly, (list, tuple)) or not all(isinstance(p, (list, tuple)) and len(p) == 2 for p in poly):
        raise ValueError(f"speed zone {z.get('id')}: polygon must be a list of [x, y] points")
    return SpeedZone(int(z["id"]), str(z["kind"]), tuple((float(x), float(y)) for x, y in poly),
                     float(z["limit_kmh"]))


def _check_speed_zones(layout: TownLayout) -> None:
    seen = set()
    for z in layout.speed_zones:
        if z.id in seen:
            raise SimError(f"duplicate speed zone id {z.id}")
        seen.add(z.id)
        if z.kind not in ZONE_KINDS:
            raise SimError(f"speed zone {z.id}: kind {z.kind!r} is not one of {', '.join(ZONE_KINDS)}")
        if not (math.isfinite(z.limit_kmh) and 1.0 <= z.limit_kmh <= 200.0):
            raise SimError(f"speed zone {z.id}: limit {z.limit_kmh} km/h is outside 1..200")
        pts = z.polygon
        if len(pts) < 3 or not all(math.isfinite(v) for p in pts for v in p):
            raise SimError(f"speed zone {z.id}: polygon needs at least three finite (x, y) points")
        area = sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(pts, pts[1:] + pts[:1])) / 2
        if abs(area) < 1.0:
            raise SimError(f"speed zone {z.id}: polygon encloses {abs(area):.2g} m^2 (at least 1 m^2)")


def _go_windows_overlap(a: TrafficLight, b: TrafficLight) -> bool:
    """Whether two lights of one cycle length are ever green-or-yellow at the same time."""
    c = a.cycle_s
    start_a, start_b = (-a.offset_s) % c, (-b.offset_s) % c  # times (mod c) where each goes green
    d = (start_b - start_a) % c
    eps = 1e-6
    return d < a.green_s + a.yellow_s - eps or c - d < b.green_s + b.yellow_s - eps


def _check_light_phases(layout: TownLayout, roads: dict[int, Road]) -> None:
    """Crossing approaches of one junction (any two not running straight through it) share one cycle
    length and are never green or yellow together; opposite approaches may be."""
    by_junction: dict[int, list[TrafficLight]] = {}
    for t in layout.traffic_lights:
        by_junction.setdefault(t.junction, []).append(t)
    for j, lights in by_junction.items():
        for i, a in enumerate(lights):
            for b in lights[i + 1:]:
                if a.road == b.road:
                    raise SimError(f"traffic lights {a.id} and {b.id} are on the same approach to junction {j}")
                (ax, ay), (bx, by) = roads[a.road].outward(j), roads[b.road].outward(j)
                if ax * bx + ay * by < -0.9:  # opposite approaches: the same phase is fine
                    continue
                if abs(a.cycle_s - b.cycle_s) > 1e-6:
                    raise SimError(
                        f"traffic lights {a.id} and {b.id} on crossing approaches to junction {j} have different "
                        f"cycles ({a.cycle_s:g} s, {b.cycle_s:g} s), so they would be green together"
                    )
                if _go_windows_overlap(a, b):
                    raise SimError(
                        f"traffic lights {a.id} and {b.id} on crossing approaches to junction {j} (roads {a.road}, "
                        f"{b.road}) are green or yellow at the same time: shift one offset_s by half a cycle"
                    )


#: The range of every physical number of a layout (m, s, rad): finite, and far wider than any town needs.
#: (key, lo, hi) per field, by the layout key of the list that holds it.
COORD_M = 100_000.0
PHYSICAL = {
    "nodes": (("x", -COORD_M, COORD_M), ("y", -COORD_M, COORD_M)),
    "traffic_lights": (("green_s", 0.0, 3600.0), ("yellow_s", 0.0, 3600.0), ("red_s", 0.0, 3600.0),
                       ("offset_s", -3600.0, 3600.0)),
    "obstacles": (("x", -COORD_M, COORD_M), ("y", -COORD_M, COORD_M), ("yaw", -100.0, 100.0),
                  ("length", 0.0, 50.0), ("width", 0.0, 50.0), ("height", 0.0, 50.0)),
    "crosswalks": (("x", -COORD_M, COORD_M), ("y", -COORD_M, COORD_M), ("yaw", -100.0, 100.0),
                   ("length", 0.0, 50.0), ("width", 0.0, 50.0)),
    "buildings": (("x", -COORD_M, COORD_M), ("y", -COORD_M, COORD_M), ("sx", 0.0, 2000.0), ("sy", 0.0, 2000.0),
                  ("height", 0.0, 1000.0), ("yaw", -100.0, 100.0)),
}


def _check_physical(layout: TownLayout) -> None:
    """Every physical number finite and in its PHYSICAL range, named by its key (``buildings[2].sx``)."""
    check_finite(layout.sidewalk_m, "sidewalk_m", 0.0, 20.0, error=SimError)
    for key, fields in PHYSICAL.items():
        for i, item in enumerate(getattr(layout, key)):
            for name, lo, hi in fields:
                check_finite(getattr(item, name), f"{key}[{i}].{name}", lo, hi, error=SimError)
    for i, r in enumerate(layout.roads):
        for x, y in r.points:
            check_finite(x, f"roads[{i}].points", -COORD_M, COORD_M, error=SimError)
            check_finite(y, f"roads[{i}].points", -COORD_M, COORD_M, error=SimError)


def validate(layout: TownLayout) -> None:
    """Raise SimError naming the first inconsistency: dangling ids, endpoints off their nodes, bad numbers."""
    _check_physical(layout)
    nodes = {n.id: n for n in layout.nodes}
    if len(nodes) != len(layout.nodes):
        raise SimError("duplicate node ids")
    if not layout.roads:
        raise SimError("a town needs at least one road")
    for n in layout.nodes:
        if not (math.isfinite(n.x) and math.isfinite(n.y)):
            raise SimError(f"node {n.id} has a non-finite position")
    roads = {}
    for r in layout.roads:
        if r.id in roads:
            raise SimError(f"duplicate road id {r.id}")
        roads[r.id] = r
        for end in (r.start, r.end):
            if end not in nodes:
                raise SimError(f"road {r.id} references unknown node {end}")
        if r.start == r.end:
            raise SimError(f"road {r.id} starts and ends at node {r.start}")
        if len(r.points) < 2:
            raise SimError(f"road {r.id} needs at least two centreline points")
        if not (2.0 <= r.width <= 30.0):
            raise SimError(f"road {r.id} width {r.width} m is outside 2..30 m")
        if not (1.0 <= r.speed_limit_kmh <= 200.0):
            raise SimError(f"road {r.id} speed limit {r.speed_limit_kmh} km/h is outside 1..200")
        for (px, py), nid in ((r.points[0], r.start), (r.points[-1], r.end)):
            if math.hypot(px - nodes[nid].x, py - nodes[nid].y) > 0.5:
                raise SimError(
                    f"road {r.id}: its centreline must start/end at node {nid} ({nodes[nid].x}, {nodes[nid].y})"
                )
    for kind, items in (("traffic light", layout.traffic_lights), ("stop sign", layout.stop_signs)):
        for t in items:
            if t.road not in roads:
                raise SimError(f"{kind} {t.id} references unknown road {t.road}")
            if t.junction not in (roads[t.road].start, roads[t.road].end):
                raise SimError(f"{kind} {t.id}: road {t.road} does not reach junction {t.junction}")
    for t in layout.traffic_lights:
        if min(t.green_s, t.red_s) <= 0 or t.yellow_s < 0:
            raise SimError(f"traffic light {t.id}: green and red must be > 0 s, yellow >= 0 s")
    _check_light_phases(layout, roads)
    for o in layout.obstacles:
        if min(o.length, o.width, o.height) <= 0:
            raise SimError(f"obstacle {o.id} must have positive size")
    for c in layout.crosswalks:
        if c.road not in roads:
            raise SimError(f"crosswalk {c.id} references unknown road {c.road}")
        if c.junction not in (roads[c.road].start, roads[c.road].end):
            raise SimError(f"crosswalk {c.id}: road {c.road} does not reach junction {c.junction}")
        if min(c.length, c.width) <= 0:
            raise SimError(f"crosswalk {c.id} must have positive size")
    for i, b in enumerate(layout.buildings):
        if min(b.sx, b.sy, b.height) <= 0:
            raise SimError(f"building {i} must have positive size")
    _check_speed_zones(layout)
