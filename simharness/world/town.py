"""Seeded procedural towns in the style of CARLA Town01: a grid of two-way roads with some interior
roads left out (so most junctions are T-junctions), traffic lights or stop signs at junctions,
buildings filling the blocks and the gaps, optional parked obstacles.

Town seeds 0..999 are meant for data collection (edge-collect's default), 1000 and up for
closed-loop evaluation, so that a policy is judged in towns it never saw.
"""
from __future__ import annotations

import math

import networkx as nx
import numpy as np

from ..errors import SimError
from .layout import Building, Node, Obstacle, Road, StopSign, TownLayout, TrafficLight

#: name -> (size x, size y in m, grid columns, grid rows, target number of junctions)
SCALES = {
    "small": (200.0, 200.0, 4, 4, 6),
    "town01": (450.0, 385.0, 5, 4, 12),
}
ROAD_WIDTH = 7.0
#: Town seeds from here up are held out for evaluation (edge-run's default suite); edge-collect stays below.
HELD_OUT_TOWN_SEEDS_FROM = 1000
SIDEWALK = 2.0


def generate_town(seed: int = 0, scale: str = "small", *, obstacles: int = 2, lights_prob: float = 0.6,
                  stop_prob: float = 0.3, speed_limit_kmh: float = 30.0) -> TownLayout:
    """A reproducible town: the same seed and arguments give the same layout.

    ``scale`` is "small" (about 200 m x 200 m, fast for tests) or "town01" (about 450 m x 385 m,
    12 junctions). Each junction gets lights with probability ``lights_prob``, else stop signs
    with probability ``stop_prob`` (relative to the rest), else no control.
    """
    if scale not in SCALES:
        raise SimError(f"unknown town scale {scale!r} (expected one of {', '.join(SCALES)})")
    if obstacles < 0:
        raise SimError("obstacles must be >= 0")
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
    lights, signs = _controls(rng, nodes, roads, lights_prob, stop_prob)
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
        },
    )
    if obstacles:
        layout = _with_obstacles(rng, layout, obstacles)
    return layout


def _grid_lines(rng: np.random.Generator, size: float, n: int) -> np.ndarray:
    widths = rng.uniform(0.8, 1.2, n - 1)
    return np.round(np.concatenate([[0.0], np.cumsum(widths / widths.sum() * size)]), 2)


def _on_border(e, nx_: int, ny_: int) -> bool:
    (x0, y0), (x1, y1) = e
    return (x0 == x1 and x0 in (0, nx_ - 1)) or (y0 == y1 and y0 in (0, ny_ - 1))


def _controls(rng, nodes, roads, lights_prob, stop_prob):
    lights, signs = [], []
    for n in nodes:
        approaches = [r for r in roads if n.id in (r.start, r.end)]
        if len(approaches) < 3:
            continue
        u = rng.uniform()
        if u < lights_prob:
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
        elif u < lights_prob + (1 - lights_prob) * stop_prob:
            for r in approaches:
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
    """Park ``count`` boxes in lanes mid-block, only where the town stays fully routable around them."""
    from .roads import RoadNetwork

    placed: list[Obstacle] = []
    tries = 0
    base = RoadNetwork(layout)
    while len(placed) < count and tries < 20 * count:
        tries += 1
        lane = base.lanes[int(rng.integers(len(base.lanes)))]
        if lane.length < 30 or any(o for o in placed if _lane_of(base, o) == lane.road):
            continue
        s = float(rng.uniform(0.35, 0.65)) * lane.length
        i = int(np.searchsorted(lane.cum, s)) - 1
        d = lane.points[i + 1] - lane.points[i]
        t = (s - lane.cum[i]) / max(lane.cum[i + 1] - lane.cum[i], 1e-9)
        x, y = lane.points[i] + t * d
        o = Obstacle(len(placed), round(float(x), 2), round(float(y), 2), round(math.atan2(d[1], d[0]), 4))
        trial = TownLayout(
            layout.nodes,
            layout.roads,
            layout.traffic_lights,
            layout.stop_signs,
            (*placed, o),
            layout.buildings,
            layout.sidewalk_m,
            layout.params,
        )
        if RoadNetwork(trial).is_routable():
            placed.append(o)
    return TownLayout(
        layout.nodes,
        layout.roads,
        layout.traffic_lights,
        layout.stop_signs,
        tuple(placed),
        layout.buildings,
        layout.sidewalk_m,
        layout.params,
    )


def _lane_of(net, o: Obstacle) -> int:
    return net.nearest_lane(o.x, o.y)[0].road


def t_junction(
    control: str | None = None,
    *,
    arm_m: float = 60.0,
    light: dict | None = None,
    walls: tuple[tuple[float, float, float, float], ...] = (),
    obstacles: tuple[Obstacle, ...] = (),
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
    return TownLayout(
        nodes,
        roads,
        lights,
        signs,
        tuple(obstacles),
        buildings,
        SIDEWALK,
        params={"generator": "edgebc.simharness.world.town.t_junction", "seed": 0, "control": control},
    )
