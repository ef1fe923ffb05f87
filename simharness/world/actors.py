"""Moving actors in a town's PyBullet world: pedestrians (capsules) and cars (boxes), their density, and
what the env reads of them.

Actors are mass-0 bodies moved kinematically with ``resetBasePositionAndOrientation``, so a touch with
the scooter is a real PyBullet contact while they never push each other or the buildings. Each control
step plans every actor once (IDM for cars, walking for pedestrians); actors within ``NEAR_M`` of the
scooter are then moved every physics substep, the rest once per control step (they cannot reach the
scooter within one). Everything is drawn from the ``rng`` handed in, which the env seeds from the
episode seed, and actors are planned in id order: the same seed gives the same motion.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import SimError
from .roads import RoadNetwork
from .vehicles import IDMParams, LanePath, Vehicle
from .walkers import PED_HEIGHT, PED_RADIUS, Pedestrian, Sidewalks

#: Actors this close to the scooter (m) are moved every physics substep; a car covers ~1 m per control step.
NEAR_M = 15.0
_AWAY = 1.0e4  # where hidden actors are parked, far outside any town


@dataclass(frozen=True)
class TrafficDensity:
    """Background actors per km of road (centreline length; both directions and sidewalks share it)."""

    walkers_per_km: float = 0.0
    cars_per_km: float = 0.0

    def __post_init__(self) -> None:
        for name, v in asdict(self).items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 200.0):
                raise SimError(f"traffic density {name}={v!r} must be a number in 0..200 per km")

    @property
    def empty(self) -> bool:
        return self.walkers_per_km == 0 and self.cars_per_km == 0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def parse(cls, value: "str | float | dict | TrafficDensity | None") -> "TrafficDensity":
        """A preset name (``TRAFFIC_PRESETS``), one number (walkers per km; cars half as many), ``walkers=W,cars=C``,
        or a dict of the same; a one-line SimError otherwise."""
        if value is None:
            return cls()
        if isinstance(value, TrafficDensity):
            return value
        if isinstance(value, dict):
            alias = {"walkers": "walkers_per_km", "cars": "cars_per_km"}
            d = {alias.get(k, k): v for k, v in value.items()}
            unknown = set(d) - set(cls.__dataclass_fields__)
            if unknown:
                raise SimError(f"unknown traffic key(s) {', '.join(sorted(unknown))} (walkers, cars)")
            return cls(**d)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return cls(float(value), float(value) / 2)
        text = str(value).strip()
        if text in TRAFFIC_PRESETS:
            return TRAFFIC_PRESETS[text]
        hint = (f"traffic {text!r}: expected a preset ({', '.join(TRAFFIC_PRESETS)}), a number of walkers per km "
                "(cars: half as many) or walkers=W,cars=C")
        try:
            if "=" not in text:
                return cls.parse(float(text))
            parts = dict(p.split("=", 1) for p in text.split(",") if p.strip())
            return cls.parse({k.strip(): float(v) for k, v in parts.items()})
        except ValueError:
            raise SimError(hint) from None


#: ``busy``: 20 walkers and 10 cars in a generated small town (1.27 km of road), the speed benchmark's load.
TRAFFIC_PRESETS = {"none": TrafficDensity(), "light": TrafficDensity(6.0, 3.0), "busy": TrafficDensity(16.0, 8.0)}


def road_km(net: RoadNetwork) -> float:
    return sum(float(np.hypot(*np.diff(np.asarray(r.points), axis=0).T).sum()) for r in net.layout.roads) / 1000


def route_junctions(net: RoadNetwork, route) -> list[tuple[int, float, float]]:
    """(node, s entering, s leaving) of every junction the route drives through, in route order."""
    out, lo = [], 0
    for sid in route.segments:
        seg = net.segments[sid]
        if seg.kind != "connector":
            continue
        ends = []
        for p in (seg.points[0], seg.points[-1]):
            d = np.hypot(*(route.waypoints[lo:] - p).T)
            i = lo + int(np.argmin(d)) if len(d) else lo
            ends.append(float(route.s[min(i, len(route.s) - 1)]))
            lo = i
        out.append((seg.from_node, ends[0], ends[1]))
    return out


def scooter_claims(junctions, s_front: float, s_back: float, speed: float) -> set[int]:
    """Junctions the scooter holds: those it is inside, or will enter within 2 s while moving."""
    lead = 2.0 * speed + 1.0 if speed > 0.3 else 0.0
    return {n for n, s_in, s_out in junctions if s_front > s_in - lead and s_back < s_out + 0.5}


class Traffic:
    """Every actor of one episode in one PyBullet world; the env calls ``begin_step``, then ``substep``
    and ``after_substep`` around each physics substep, and reads ``infos`` and ``circles``."""

    def __init__(self, world, net: RoadNetwork, lights: dict, rng: np.random.Generator):
        self.world, self.net, self.lights, self.rng = world, net, lights, rng
        self.p, self.c = world.p, world.client
        self.actors: list = []
        self.body_of: dict[int, int] = {}
        self.actor_of_body: dict[int, int] = {}
        self.claims: dict[int, int] = {}
        self.scooter_claims: set[int] = set()
        self.contact_speed: dict[int, float] = {}  # body -> scooter speed just before its first touch this step
        self.touched: set[int] = set()
        self._sidewalks: Sidewalks | None = None
        self._near: list = []
        self._moves: dict[int, tuple] = {}
        self._n = 1
        self._speed_before = 0.0
        self.pose: dict[int, tuple[float, float, float]] = {}  # actor id -> (x, y, yaw) now
        self._cache = None
        p, c = self.p, self.c
        self._shape = {
            "pedestrian": p.createCollisionShape(p.GEOM_CAPSULE, radius=PED_RADIUS, height=PED_HEIGHT - 2 * PED_RADIUS,
                                                 physicsClientId=c),
            "vehicle": p.createCollisionShape(p.GEOM_BOX, halfExtents=[Vehicle.length / 2, Vehicle.width / 2,
                                                                       Vehicle.height / 2], physicsClientId=c),
        }

    @property
    def sidewalks(self) -> Sidewalks:
        if self._sidewalks is None:
            self._sidewalks = Sidewalks(self.net)
        return self._sidewalks

    # ---- adding actors -------------------------------------------------------------------------
    def _register(self, actor):
        p = self.p
        z = PED_HEIGHT / 2 if actor.kind == "pedestrian" else Vehicle.height / 2
        actor.z = z
        body = p.createMultiBody(0, self._shape[actor.kind], basePosition=[_AWAY, _AWAY, z], physicsClientId=self.c)
        self.world.add_body_kind(body, actor.kind)
        self.body_of[actor.id] = body
        self.actor_of_body[body] = actor.id
        self.actors.append(actor)
        self._place(actor, actor.pose())
        return actor

    def add_vehicle(self, segments: list[int], s: float, v: float, idm: IDMParams, **flags) -> Vehicle:
        rng = np.random.default_rng(int(self.rng.integers(2**63)))
        return self._register(Vehicle(len(self.actors), LanePath(self.net, segments, rng), s, v, idm, **flags))

    def add_pedestrian(self, points, speed: float, **kw) -> Pedestrian:
        return self._register(Pedestrian(len(self.actors), points, speed, **kw))

    def add_static(self, x: float, y: float, yaw: float, length: float, width: float, height: float) -> int:
        """A parked box (kind "obstacle") standing for this episode only."""
        p, c = self.p, self.c
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[length / 2, width / 2, height / 2], physicsClientId=c)
        body = p.createMultiBody(0, shape, basePosition=[x, y, height / 2],
                                 baseOrientation=p.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=c)
        self.world.add_body_kind(body, "obstacle")
        return body

    def spawn(self, density: TrafficDensity, avoid_xy) -> None:
        """Background cars on random lanes (12 m apart, 20 m from ``avoid_xy``, the scooter's start) and walkers
        on random sidewalks (3 m from it), as many as ``density`` asks for this town's road length."""
        km, rng = road_km(self.net), self.rng
        lanes = [ln for ln in self.net.lanes if ln.length > 12 and not ln.blocked]
        placed: list[tuple[float, float]] = []
        for _ in range(int(round(density.cars_per_km * km))):
            for _try in range(50):
                lane = lanes[int(rng.integers(len(lanes)))]
                s = float(rng.uniform(5.0, lane.length - 5.0))
                x, y = np.interp(s, lane.cum, lane.points[:, 0]), np.interp(s, lane.cum, lane.points[:, 1])
                if math.dist((x, y), avoid_xy) < 20 or any(math.dist((x, y), q) < 12 for q in placed):
                    continue
                idm = IDMParams.draw(rng, lane.speed_limit)
                self.add_vehicle([lane.id], s, 0.5 * idm.v0, idm)
                placed.append((x, y))
                break
        sw = self.sidewalks
        legs = sorted(sw.legs)
        for _ in range(int(round(density.walkers_per_km * km))):
            for _try in range(50):
                key = legs[int(rng.integers(len(legs)))]
                road = sw.road[key[0]]
                to_node = road.end if rng.uniform() < 0.5 else road.start
                pts = sw.oriented(key, to_node)
                walker = Pedestrian(-1, pts, 1.0)
                s = float(rng.uniform(0.0, walker.cum[-1] * 0.9))
                walker.s = s
                if math.dist(walker.pose()[:2], avoid_xy) < 3.0:
                    continue
                ped_rng = np.random.default_rng(int(rng.integers(2**63)))
                w = self.add_pedestrian(pts, float(rng.uniform(1.0, 1.6)), sidewalks=sw, leg=key, to_node=to_node,
                                        rng=ped_rng)
                w.s = s
                self._place(w, w.pose())
                break

    # ---- stepping ------------------------------------------------------------------------------
    def _place(self, actor, pose) -> None:
        self.pose[actor.id] = pose
        x, y, yaw = pose
        if actor.hidden:
            x, y = _AWAY + 10 * actor.id, _AWAY
        h = 0.5 * yaw  # the quaternion of a yaw-only rotation, without a call into PyBullet
        self.p.resetBasePositionAndOrientation(self.body_of[actor.id], [x, y, actor.z],
                                               [0.0, 0.0, math.sin(h), math.cos(h)], physicsClientId=self.c)

    def begin_step(self, t: float, dt: float, substeps: int, scooter: tuple, claims: set[int]) -> None:
        """Plan and advance every actor over the coming control step of ``dt`` s; ``scooter`` is (x, y, yaw,
        speed) now, ``claims`` the junctions it holds."""
        sx, sy, syaw, sv = scooter
        self.scooter_claims = claims
        self._cache = None
        self.touched, self.contact_speed = set(), {}
        cars = [a for a in self.actors if a.kind == "vehicle" and not a.hidden]
        peds = [a for a in self.actors if a.kind == "pedestrian" and not a.hidden]
        poses = dict(self.pose)
        rows, kinds = [], []
        for a in cars:
            x, y, yaw = poses[a.id]
            rows.append((x, y, a.v, math.cos(yaw), math.sin(yaw), a.length / 2))
            kinds.append("vehicle")
        n_cars = len(rows)
        rows.append((sx, sy, sv, math.cos(syaw), math.sin(syaw), 0.5))
        kinds.append("scooter")
        for a in peds:
            x, y, yaw = poses[a.id]
            for lead in (0.0, 1.0):  # where it is and where it will be in a second
                rows.append((x + lead * a.v * math.cos(yaw), y + lead * a.v * math.sin(yaw), 0.0, 1.0, 0.0, PED_RADIUS))
                kinds.append("pedestrian")
        obs = np.array(rows, float).reshape(-1, 6)
        reach2 = (40.0 + 5.0) ** 2
        if cars:
            close = ((obs[:n_cars, None, 0] - obs[None, :, 0]) ** 2 + (obs[:n_cars, None, 1] - obs[None, :, 1]) ** 2
                     < reach2)
            close[np.arange(n_cars), np.arange(n_cars)] = False
        for i, a in enumerate(cars):
            keep = np.flatnonzero(close[i])
            a.plan(t, dt, self.lights, obs[keep], [kinds[j] for j in keep], self.claims, claims)
        movers = np.array([(r[0], r[1], r[2] * r[3], r[2] * r[4]) for r in rows[: n_cars + 1]]).reshape(-1, 4)
        for a in peds:
            a.plan(t, dt, movers, (sx, sy) if a.background else None, poses[a.id])
        self._moves, self._near, self._n = {}, [], substeps
        for a in self.actors:
            was_hidden, s_before = a.hidden, a.s
            a.advance(dt)
            if a.hidden and not was_hidden and getattr(a, "claim", None) is not None:
                # a car that has just left the world frees the junction it held (else the junction stays
                # held for good and every car behind waits at it until the episode times out)
                if self.claims.get(a.claim) == a.id:
                    del self.claims[a.claim]
                a.claim = None
            p0 = poses[a.id]
            p1 = a.pose() if a.s != s_before or a.hidden != was_hidden else p0
            self.pose[a.id] = p1
            near = not a.hidden and min(math.dist(p0[:2], (sx, sy)), math.dist(p1[:2], (sx, sy))) < NEAR_M
            if near and not was_hidden:
                self._near.append(a)
                self._moves[a.id] = (p0, p1)
            elif p0 != p1 or a.hidden != was_hidden:
                self._place(a, p1)

    def substep(self, k: int) -> None:
        if not self._near:
            return
        f = (k + 1) / self._n
        for a in self._near:
            (x0, y0, _), (x1, y1, yaw1) = self._moves[a.id]
            self._place(a, (x0 + f * (x1 - x0), y0 + f * (y1 - y0), yaw1))
        vx, vy, _ = self.p.getBaseVelocity(self.world.scooter.body, physicsClientId=self.c)[0]
        self._speed_before = math.hypot(vx, vy)

    def after_substep(self) -> None:
        """Record which actors touch the scooter after this substep, and its speed just before the first touch."""
        if not self._near:
            return
        for body in self.world.touching():
            if body in self.actor_of_body:
                self.touched.add(body)
                self.contact_speed.setdefault(body, self._speed_before)

    # ---- what the env reads --------------------------------------------------------------------
    def _arrays(self):
        """(actors shown, poses N x 3, speeds N) of the visible actors, computed once per step."""
        if self._cache is None:
            shown = [a for a in self.actors if not a.hidden]
            pose = np.array([self.pose[a.id] for a in shown], float).reshape(-1, 3)
            self._cache = (shown, pose, np.array([a.v for a in shown], float))
        return self._cache

    def infos(self) -> list[dict]:
        shown, pose, v = self._arrays()
        if not shown:
            return []
        c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        xy = np.round(pose[:, :2], 3).tolist()
        yaw = np.round(pose[:, 2], 4).tolist()
        vx, vy = np.round(v * c, 3).tolist(), np.round(v * s, 3).tolist()
        return [{"id": a.id, "kind": a.kind, "x": xy[i][0], "y": xy[i][1], "yaw": yaw[i], "vx": vx[i], "vy": vy[i],
                 "length": a.length, "width": a.width} for i, a in enumerate(shown)]

    def footprints(self) -> list[np.ndarray]:
        """Each visible actor's footprint as its four world-frame corners (a pedestrian: a 0.7 m square)."""
        shown, pose, _ = self._arrays()
        out = []
        for a, (x, y, yaw) in zip(shown, pose):
            c, s = math.cos(yaw), math.sin(yaw)
            hl, hw = a.length / 2, a.width / 2
            out.append(np.array([(x + dx * c - dy * s, y + dx * s + dy * c)
                                 for dx, dy in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]))
        return out

    def circles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The actors as circles for conflict prediction: (actor ids, centres N x 2, velocities N x 2, radii);
        a car is three circles along its length."""
        shown, pose, v = self._arrays()
        if not shown:
            z = np.zeros((0, 2))
            return np.zeros(0, int), z, z, np.zeros(0)
        car = np.array([a.kind == "vehicle" for a in shown])
        ids = np.array([a.id for a in shown])
        offs = np.array([0.0, -1.5, 1.5])
        rep = np.where(car, 3, 1)
        idx = np.repeat(np.arange(len(shown)), rep)
        k = np.concatenate([np.arange(r) for r in rep])
        c, s = np.cos(pose[idx, 2]), np.sin(pose[idx, 2])
        o = offs[k]
        xy = np.stack([pose[idx, 0] + o * c, pose[idx, 1] + o * s], axis=1)
        vel = np.stack([v[idx] * c, v[idx] * s], axis=1)
        rad = np.where(car[idx], 0.95, PED_RADIUS)
        return ids[idx], xy, vel, rad
