"""Seeded procedural towns in the style of CARLA Town01: a grid of two-way roads with some interior
roads left out (so most junctions are T-junctions), traffic lights, two-way or all-way stops at
junctions in the shares a ``ControlMix`` asks for, buildings filling the blocks and the gaps,
optional parked cars (4-5 m, at the curb: the scooter swings around them within its lane) and slow zones
(school streets and shared pedestrian areas, drawn from a stream of their own so that they leave the rest
of a seed's town as it was).

Town seeds 0..999 are meant for data collection (edge-collect's default), 1000 and up for
closed-loop evaluation, so that a policy is judged in towns it never saw.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import networkx as nx
import numpy as np

from ..errors import SimError
from .layout import Building, Crosswalk, Node, Obstacle, Road, SpeedZone, StopSign, TownLayout, TrafficLight

#: name -> (size x, size y in m, grid columns, grid rows, target number of junctions)
SCALES = {
    "small": (200.0, 200.0, 4, 4, 6),
    "town01": (450.0, 385.0, 5, 4, 12),
}
ROAD_WIDTH = 7.0
#: Town seeds from here up are held out for evaluation (edge-run's default suite); edge-collect stays below.
HELD_OUT_TOWN_SEEDS_FROM = 1000
SIDEWALK = 2.0
#: Parked cars: length, width and height ranges (m), and the gap they leave to the curb. Cars in Europe's
#: best-selling classes run 4.0-4.9 m long and 1.75-1.85 m wide (mirrors folded).
PARKED_LENGTH_M = (4.0, 5.0)
PARKED_WIDTH_M = (1.75, 1.9)
PARKED_HEIGHT_M = (1.4, 1.6)
CURB_GAP_M = 0.2
#: Slow-zone limits (km/h): walking pace in a shared pedestrian area, a little above it in a school street,
#: the range e-scooter operators geofence such zones at.
ZONE_LIMIT_KMH = {"shared": 6.0, "school": 10.0}
#: A crosswalk's centre lies this far outside a junction's area (where the lanes and their stop lines end):
#: a 3 m zebra then spans 2.5-5.5 m before the stop line, clear of a scooter waiting at the line.
CROSSWALK_SETBACK_M = 4.0
CROSSWALK_WIDTH_M = 3.0


@dataclass(frozen=True)
class ControlMix:
    """Shares of a town's junctions (three or more roads) with each control; the rest have none.

    ``lights``: traffic lights on every approach, the two crossing directions in turn;
    ``stop``: a two-way stop, stop signs on the minor road only (the major road is the straightest
    pair of approaches, east-west on a tie); ``all_way``: a stop sign on every approach.
    The shares are met exactly, up to rounding to whole junctions (largest remainder).
    """

    lights: float = 0.6
    stop: float = 0.0
    all_way: float = 0.12

    def __post_init__(self) -> None:
        for name, v in asdict(self).items():
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise SimError(f"control share {name}={v!r} must be a number in 0..1")
        if self.lights + self.stop + self.all_way > 1.0 + 1e-9:
            raise SimError(f"control shares add up to {self.lights + self.stop + self.all_way:g} (at most 1)")

    @property
    def none(self) -> float:
        return max(0.0, 1.0 - self.lights - self.stop - self.all_way)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def parse(cls, text: "str | dict | ControlMix") -> "ControlMix":
        """A preset name (``CONTROL_PRESETS``), ``lights=0.4,stop=0.2,all_way=0.3`` (missing shares are
        0), or a dict of the same; a one-line SimError otherwise."""
        if isinstance(text, ControlMix):
            return text
        if isinstance(text, dict):
            unknown = set(text) - set(cls.__dataclass_fields__)
            if unknown:
                raise SimError(f"unknown control share(s) {', '.join(sorted(unknown))} (lights, stop, all_way)")
            return cls(**{k: 0.0 for k in cls.__dataclass_fields__} | text)
        text = str(text).strip()
        if text in CONTROL_PRESETS:
            return CONTROL_PRESETS[text]
        shares: dict[str, float] = {}
        for part in filter(None, (p.strip() for p in text.split(","))):
            key, eq, val = part.partition("=")
            try:
                shares[key.strip().replace("-", "_")] = float(val) if eq else float("nan")
            except ValueError:
                shares[key.strip()] = float("nan")
        bad = [k for k, v in shares.items() if v != v]
        if not shares or bad:
            raise SimError(
                f"controls {text!r}: expected a preset ({', '.join(CONTROL_PRESETS)}) "
                "or shares like lights=0.4,stop=0.2,all_way=0.3"
            )
        return cls.parse(shares)


#: Named mixes. ``default``: the generator's and edge-collect's (about today's Town01 mix);
#: ``eval``: edge-run's default suite, every junction but one in ten controlled, so a 50-route run
#: crosses about 5 controlled stop lines per km (1 per 0.5 km is the floor it must keep);
#: ``all``: every junction controlled, most of them all-way stops (the stop-compliance benchmark).
CONTROL_PRESETS = {
    "default": ControlMix(),
    "eval": ControlMix(lights=0.4, stop=0.2, all_way=0.3),
    "all": ControlMix(lights=0.2, stop=0.2, all_way=0.6),
}


def generate_town(seed: int = 0, scale: str = "small", *, obstacles: int = 2, controls: ControlMix | str | None = None,
                  speed_limit_kmh: float = 30.0, speed_zones: int = 2) -> TownLayout:
    """A reproducible town: the same seed and arguments give the same layout.

    ``scale`` is "small" (about 200 m x 200 m, fast for tests) or "town01" (about 450 m x 385 m,
    12 junctions). ``controls`` (a ``ControlMix`` or its text form; default ``ControlMix()``) says
    which share of the junctions gets lights, a two-way stop or an all-way stop. ``obstacles`` cars
    are parked at the curb mid-block; ``speed_zones`` slow zones alternate school streets and shared
    areas around junctions.
    """
    mix = ControlMix() if controls is None else ControlMix.parse(controls)
    if scale not in SCALES:
        raise SimError(f"unknown town scale {scale!r} (expected one of {', '.join(SCALES)})")
    if obstacles < 0:
        raise SimError("obstacles must be >= 0")
    if speed_zones < 0:
        raise SimError("speed_zones must be >= 0")
    sx, sy, nx_, ny_, target = SCALES[scale]
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x70E7]))
    xs = _grid_lines(rng, sx, nx_)
    ys = _grid_lines(rng, sy, ny_)
    g = nx.grid_2d_graph(nx_, ny_)
    interior = [e for e in g.edges if not _on_border(e, nx_, ny_)]
    rng.shuffle(interior)
    for u, v in interior:
        if sum(1 for n in g.nodes if g.degree(n) >= 3) <= target:
            break
        if g.degree(u) <= 2 or g.degree(v) <= 2:
            continue  # keep every node on a loop: no dead ends
        g.remove_edge(u, v)
        if not nx.is_connected(g):
            g.add_edge(u, v)
    ids = {n: i for i, n in enumerate(sorted(g.nodes))}
    nodes = tuple(Node(ids[n], float(xs[n[0]]), float(ys[n[1]])) for n in sorted(g.nodes))
    roads = []
    for u, v in sorted(g.edges):
        a, b = (u, v) if u < v else (v, u)
        roads.append(
            Road(
                len(roads),
                ids[a],
                ids[b],
                ((float(xs[a[0]]), float(ys[a[1]])), (float(xs[b[0]]), float(ys[b[1]]))),
                ROAD_WIDTH,
                speed_limit_kmh,
            )
        )
    lights, signs = _controls(rng, nodes, roads, mix)
    buildings = _buildings(rng, g, xs, ys)
    layout = TownLayout(
        nodes,
        tuple(roads),
        lights,
        signs,
        (),
        buildings,
        SIDEWALK,
        params={
            "generator": "edgebc.simharness.world.town",
            "seed": int(seed),
            "scale": scale,
            "size_m": [sx, sy],
            "obstacles": int(obstacles),
            "controls": mix.to_dict(),
            "speed_zones": int(speed_zones),
        },
    )
    if obstacles:
        layout = _with_obstacles(rng, layout, obstacles)
    if speed_zones:
        zone_rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5A0E]))
        layout = replace(layout, speed_zones=_speed_zones(zone_rng, layout, speed_zones))
    return replace(layout, crosswalks=crosswalks_at_junctions(layout))


def crosswalks_at_junctions(layout: TownLayout) -> tuple[Crosswalk, ...]:
    """A zebra across every approach of every junction (three or more roads), ``CROSSWALK_SETBACK_M``
    outside the junction's area. Pure geometry, no random draws, so adding them changes nothing else."""
    out = []
    width_at: dict[int, float] = {}
    for r in layout.roads:
        for e in (r.start, r.end):
            width_at[e] = max(width_at.get(e, 0.0), r.width)
    for n in layout.junctions:
        radius = width_at[n.id] / 2 + 1.5  # RoadNetwork.node_radius of a junction
        for r in layout.roads:
            if n.id not in (r.start, r.end):
                continue
            pts = np.asarray(r.points if r.start == n.id else r.points[::-1], float)
            cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
            d = radius + CROSSWALK_SETBACK_M
            if d > cum[-1] / 2:
                continue  # too short a road for a zebra outside both its junctions
            x, y = np.interp(d, cum, pts[:, 0]), np.interp(d, cum, pts[:, 1])
            i = min(int(np.searchsorted(cum, d)), len(pts) - 1)
            dx, dy = pts[i] - pts[max(i - 1, 0)]
            out.append(Crosswalk(len(out), r.id, n.id, round(float(x), 3), round(float(y), 3),
                                 round(math.atan2(dy, dx) + math.pi / 2, 4), r.width, CROSSWALK_WIDTH_M))
    return tuple(out)


def _grid_lines(rng: np.random.Generator, size: float, n: int) -> np.ndarray:
    widths = rng.uniform(0.8, 1.2, n - 1)
    return np.round(np.concatenate([[0.0], np.cumsum(widths / widths.sum() * size)]), 2)


def _on_border(e, nx_: int, ny_: int) -> bool:
    (x0, y0), (x1, y1) = e
    return (x0 == x1 and x0 in (0, nx_ - 1)) or (y0 == y1 and y0 in (0, ny_ - 1))


def _shares_to_counts(shares: list[float], n: int) -> list[int]:
    """Whole junction counts for ``shares`` of ``n`` (largest remainder; they sum to ``n``)."""
    raw = [x * n for x in shares]
    counts = [int(math.floor(x + 1e-9)) for x in raw]
    for i in sorted(range(len(raw)), key=lambda i: counts[i] - raw[i])[: n - sum(counts)]:
        counts[i] += 1
    return counts


def _minor_approaches(node_id: int, approaches: list[Road]) -> list[Road]:
    """The approaches off the major road: the major road is the straightest pair (east-west on a tie)."""
    best, key = None, None
    for i in range(len(approaches)):
        for j in range(i + 1, len(approaches)):
            a, b = np.array(approaches[i].outward(node_id)), np.array(approaches[j].outward(node_id))
            k = (round(float(a @ b), 6), -round(abs(float(a[0])), 6))  # straightest, then most east-west
            if key is None or k < key:
                best, key = (i, j), k
    return [r for k, r in enumerate(approaches) if k not in best]


def _controls(rng, nodes, roads, mix: ControlMix):
    junctions = [n for n in nodes if sum(n.id in (r.start, r.end) for r in roads) >= 3]
    kinds = ["lights", "stop", "all_way", "none"]
    plan = [k for k, c in zip(kinds, _shares_to_counts([mix.lights, mix.stop, mix.all_way, mix.none], len(junctions)))
            for _ in range(c)]
    kind_of = {n.id: plan[i] for i, n in zip(rng.permutation(len(junctions)), junctions)}
    lights, signs = [], []
    for n in junctions:
        approaches = [r for r in roads if n.id in (r.start, r.end)]
        kind = kind_of[n.id]
        if kind == "lights":
            green = float(rng.uniform(8, 12))
            yellow, all_red = 3.0, 1.0
            cycle = 2 * (green + yellow + all_red)
            off = float(rng.uniform(0, cycle))
            for r in approaches:
                horizontal = abs(r.points[-1][0] - r.points[0][0]) >= abs(r.points[-1][1] - r.points[0][1])
                o = off if horizontal else (off - (green + yellow + all_red)) % cycle
                lights.append(
                    TrafficLight(
                        len(lights),
                        n.id,
                        r.id,
                        round(green, 2),
                        yellow,
                        round(cycle - green - yellow, 2),
                        round(o % cycle, 2),
                    )
                )
        elif kind in ("stop", "all_way"):
            for r in approaches if kind == "all_way" else _minor_approaches(n.id, approaches):
                signs.append(StopSign(len(signs), n.id, r.id))
    return tuple(lights), tuple(signs)


def _buildings(rng, g, xs, ys) -> tuple[Building, ...]:
    inset = ROAD_WIDTH / 2 + SIDEWALK + 0.5
    out = []

    def box(x0, y0, x1, y1):
        if x1 - x0 > 2 and y1 - y0 > 2:
            out.append(
                Building(
                    round((x0 + x1) / 2, 2),
                    round((y0 + y1) / 2, 2),
                    round(x1 - x0, 2),
                    round(y1 - y0, 2),
                    round(float(rng.uniform(6, 25)), 1),
                )
            )

    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            x0, x1, y0, y1 = xs[i] + inset, xs[i + 1] - inset, ys[j] + inset, ys[j + 1] - inset
            # two to four buildings per block, split at a random point with a 4 m alley
            cx = float(rng.uniform(0.35, 0.65)) * (x1 - x0) + x0
            cy = float(rng.uniform(0.35, 0.65)) * (y1 - y0) + y0
            if rng.uniform() < 0.5:
                (
                    box(x0, y0, cx - 2, cy - 2),
                    box(cx + 2, y0, x1, cy - 2),
                    box(x0, cy + 2, cx - 2, y1),
                    box(cx + 2, cy + 2, x1, y1),
                )
            else:
                box(x0, y0, cx - 2, y1), box(cx + 2, y0, x1, y1)
    # fill where an interior road was left out, so that driving "straight on" at a T ends in a wall
    for i in range(len(xs)):
        for j in range(len(ys)):
            if i + 1 < len(xs) and not g.has_edge((i, j), (i + 1, j)):
                box(xs[i] + inset, ys[j] - inset, xs[i + 1] - inset, ys[j] + inset)
            if j + 1 < len(ys) and not g.has_edge((i, j), (i, j + 1)):
                box(xs[i] - inset, ys[j] + inset, xs[i] + inset, ys[j + 1] - inset)
    # a ring of buildings outside the town edge
    x0, x1, y0, y1, d = xs[0], xs[-1], ys[0], ys[-1], 15.0
    box(x0 - inset - d, y0 - inset - d, x1 + inset + d, y0 - inset)
    box(x0 - inset - d, y1 + inset, x1 + inset + d, y1 + inset + d)
    box(x0 - inset - d, y0 - inset, x0 - inset, y1 + inset)
    box(x1 + inset, y0 - inset, x1 + inset + d, y1 + inset)
    return tuple(out)


def _with_obstacles(rng, layout: TownLayout, count: int) -> TownLayout:
    """Park ``count`` cars at the curb mid-block, one per road at most, only where the town stays fully
    routable around them (at the curb they leave room in the lane, so they do)."""
    from .roads import RoadNetwork

    placed: list[Obstacle] = []
    tries = 0
    base = RoadNetwork(layout)
    while len(placed) < count and tries < 20 * count:
        tries += 1
        lane = base.lanes[int(rng.integers(len(base.lanes)))]
        if lane.length < 30 or any(o for o in placed if _lane_of(base, o) == lane.road):
            continue
        length = float(rng.uniform(*PARKED_LENGTH_M))
        width = float(rng.uniform(*PARKED_WIDTH_M))
        height = float(rng.uniform(*PARKED_HEIGHT_M))
        s = float(rng.uniform(0.35, 0.65)) * lane.length
        i = int(np.searchsorted(lane.cum, s)) - 1
        d = lane.points[i + 1] - lane.points[i]
        t = (s - lane.cum[i]) / max(lane.cum[i + 1] - lane.cum[i], 1e-9)
        x, y = lane.points[i] + t * d
        u = d / np.linalg.norm(d)
        right = lane.lane_width / 2 - CURB_GAP_M - width / 2  # from the lane's centreline toward the curb
        x, y = x + right * u[1], y - right * u[0]
        o = Obstacle(len(placed), round(float(x), 2), round(float(y), 2), round(math.atan2(d[1], d[0]), 4),
                     round(length, 2), round(width, 2), round(height, 2))
        if RoadNetwork(replace(layout, obstacles=(*placed, o))).is_routable():
            placed.append(o)
    return replace(layout, obstacles=tuple(placed))


def _speed_zones(rng, layout: TownLayout, count: int) -> tuple[SpeedZone, ...]:
    """``count`` slow zones, alternating a school street (a mid-block stretch of 40-70 m of one road, sidewalks
    included) and a shared area (a square over a junction and 10-15 m of each road into it)."""
    zones: list[SpeedZone] = []
    half = ROAD_WIDTH / 2 + layout.sidewalk_m
    roads = [r for r in layout.roads if math.dist(r.points[0], r.points[-1]) > 60.0]
    junctions = layout.junctions
    used_roads: set[int] = set()
    used_nodes: set[int] = set()
    for k in range(count):
        kind = ("school", "shared")[k % 2]
        if kind == "school" and roads:
            free = [r for r in roads if r.id not in used_roads] or roads
            r = free[int(rng.integers(len(free)))]
            used_roads.add(r.id)
            (x0, y0), (x1, y1) = r.points[0], r.points[-1]
            total = math.hypot(x1 - x0, y1 - y0)
            ux, uy = (x1 - x0) / total, (y1 - y0) / total
            length = min(float(rng.uniform(40.0, 70.0)), total - 20.0)
            a = float(rng.uniform(10.0, total - 10.0 - length))
            corners = [(a, -half), (a + length, -half), (a + length, half), (a, half)]
            poly = tuple((round(x0 + s * ux - d * uy, 2), round(y0 + s * uy + d * ux, 2)) for s, d in corners)
        elif junctions:
            free_nodes = [n for n in junctions if n.id not in used_nodes] or junctions
            n = free_nodes[int(rng.integers(len(free_nodes)))]
            used_nodes.add(n.id)
            h = half + float(rng.uniform(10.0, 15.0))
            poly = tuple((round(n.x + dx, 2), round(n.y + dy, 2)) for dx, dy in ((-h, -h), (h, -h), (h, h), (-h, h)))
        else:
            continue
        zones.append(SpeedZone(len(zones), kind, poly, ZONE_LIMIT_KMH[kind]))
    return tuple(zones)


def _lane_of(net, o: Obstacle) -> int:
    return net.nearest_lane(o.x, o.y)[0].road


def t_junction(
    control: str | None = None,
    *,
    arm_m: float = 60.0,
    light: dict | None = None,
    walls: tuple[tuple[float, float, float, float], ...] = (),
    obstacles: tuple[Obstacle, ...] = (),
    speed_zones: tuple[SpeedZone, ...] = (),
) -> TownLayout:
    """A tiny hand-made town (for tests and as a layout example): a straight road from (-arm, 0) to
    (arm, 0) with a side road north from (0, 0). ``control`` puts a traffic light (``light`` overrides
    its timing) or a stop sign on the west approach; ``walls`` are extra buildings (x, y, sx, sy)."""
    nodes = (Node(0, -arm_m, 0.0), Node(1, 0.0, 0.0), Node(2, arm_m, 0.0), Node(3, 0.0, arm_m * 2 / 3))
    roads = tuple(
        Road(i, a, b, ((nodes[a].x, nodes[a].y), (nodes[b].x, nodes[b].y)), ROAD_WIDTH, 30.0)
        for i, (a, b) in enumerate(((0, 1), (1, 2), (1, 3)))
    )
    lights: tuple[TrafficLight, ...] = ()
    signs: tuple[StopSign, ...] = ()
    if control == "light":
        lights = (TrafficLight(0, 1, 0, **(light or {})),)
    elif control == "stop_sign":
        signs = (StopSign(0, 1, 0),)
    elif control is not None:
        raise SimError(f"unknown control {control!r} (expected 'light', 'stop_sign' or None)")
    buildings = tuple(Building(x, y, sx, sy, 5.0) for x, y, sx, sy in walls)
    layout = TownLayout(
        nodes,
        roads,
        lights,
        signs,
        tuple(obstacles),
        buildings,
        SIDEWALK,
        params={"generator": "edgebc.simharness.world.town.t_junction", "seed": 0, "control": control},
        speed_zones=tuple(speed_zones),
    )
    return replace(layout, crosswalks=crosswalks_at_junctions(layout))
