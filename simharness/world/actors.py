"""Moving actors in a town's PyBullet world: pedestrians (capsules) and cars (boxes), their density, and
what the env reads of them.

Actors are mass-0 rigid bodies (maximal coordinates: no per-substep cost, see ``physics``) moved kinematically
with ``resetBasePositionAndOrientation``, so a touch with the scooter is a real PyBullet contact while they
never push each other or the buildings. Each control step plans every actor once, all of a kind together as
array operations (``kinematics``: IDM and leader search for cars; walkers' in-the-way test; every actor's
advance along its path); actors within ``NEAR_M`` of the scooter are then moved every physics substep, the
rest once per control step (they cannot reach the scooter within one), and those beyond ``COARSE_M`` every
``COARSE_EVERY`` steps. Everything is drawn from the ``rng`` handed in, which the env seeds from the episode
seed, and actors are planned in id order: the same seed gives the same motion.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import SimError
from .kinematics import idm_free, leader_accel, pad_samples
from .layout import Obstacle
from .roads import RoadNetwork
from .vehicles import LEADER_LATERAL_M, LOOKAHEAD_M, IDMParams, LanePath, Vehicle
from .walkers import IN_THE_WAY_AHEAD_M, IN_THE_WAY_SIDE_M, PED_HEIGHT, PED_RADIUS, Pedestrian, Sidewalks

#: Actors this close to the scooter (m), at the start or the end of a control step, are moved every physics
#: substep; the rest jump to their end-of-step pose at once. Nothing farther can touch the scooter within the
#: step: a touch needs the centres within 3.1 m (a car's half diagonal, 2.4 m, plus the scooter's, 0.7 m), and in
#: one 0.1 s step a car at 17 m/s and the scooter at top speed close at most 2.3 m, so the gap mid-step is at
#: least the nearer end's minus 1.2 m. 6 m leaves room for cars up to ~50 m/s. (Rays are cast after the step,
#: when every body is at its end pose either way.)
NEAR_M = 6.0
#: Beyond this distance from the scooter (m) an actor's body is moved only every ``COARSE_EVERY`` control
#: steps: in that time (0.4 s) no car closes the 25 m to ``NEAR_M``, and no range beam reaches that far.
COARSE_M = 40.0
COARSE_EVERY = 4
_AWAY = 1.0e4  # where hidden actors are parked, far outside any town
_SIDEWALKS: "weakref.WeakKeyDictionary[RoadNetwork, Sidewalks]" = weakref.WeakKeyDictionary()
_CORNERS = np.array([(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)])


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


def _cos_sin(yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of each yaw through libm, as the scalar code: numpy's SIMD cos/sin can differ in the last bit."""
    y = yaw.tolist()
    return np.array([math.cos(v) for v in y], float), np.array([math.sin(v) for v in y], float)


class Traffic:
    """Every actor of one episode in one PyBullet world; the env calls ``begin_step``, then ``substep``
    and ``after_substep`` around each physics substep, and reads ``infos`` and ``circles``."""

    def __init__(self, world, net: RoadNetwork, lights: dict, rng: np.random.Generator):
        self.world, self.net, self.lights, self.rng = world, net, lights, rng
        self.p, self.c = world.p, world.client
        self.actors: list = []
        self._cars: list = []  # the vehicles of ``actors`` and its pedestrians, each in id order
        self._peds: list = []
        self.body_of: dict[int, int] = {}
        self.actor_of_body: dict[int, int] = {}
        self.claims: dict[int, int] = {}
        self.scooter_claims: set[int] = set()
        self.contact_speed: dict[int, float] = {}  # body -> scooter speed just before its first touch this step
        self.touched: set[int] = set()
        self.statics: list[Obstacle] = []  # this episode's parked boxes (``add_static``)
        self._sidewalks: Sidewalks | None = None
        self._near: list = []
        self._from = self._to = np.zeros((0, 3))
        self._n = 1
        self._speed_before = 0.0
        self.poses = np.zeros((0, 3))  # row = actor id: (x, y, yaw) now
        self._stale = np.zeros(0, bool)  # far actors whose body lags its pose (moved at the coarser rate)
        self._step_no = 0
        self._cache = None
        self._infos: list[dict] | None = None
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
            # pure geometry of the town, so shared by every episode on it (with the corner turns it caches)
            if self.net not in _SIDEWALKS:
                _SIDEWALKS[self.net] = Sidewalks(self.net)
            self._sidewalks = _SIDEWALKS[self.net]
        return self._sidewalks

    # ---- adding actors -------------------------------------------------------------------------
    def _register(self, actor):
        p = self.p
        z = PED_HEIGHT / 2 if actor.kind == "pedestrian" else Vehicle.height / 2
        actor.z = z
        body = p.createMultiBody(0, self._shape[actor.kind], basePosition=[_AWAY, _AWAY, z], useMaximalCoordinates=1,
                                 physicsClientId=self.c)
        self.world.add_body_kind(body, actor.kind)
        self.body_of[actor.id] = body
        self.actor_of_body[body] = actor.id
        self.actors.append(actor)
        (self._cars if actor.kind == "vehicle" else self._peds).append(actor)
        self.poses = np.vstack([self.poses, np.zeros((1, 3))])
        self._stale = np.append(self._stale, False)
        self.put(actor, actor.pose())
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
                                 baseOrientation=p.getQuaternionFromEuler([0, 0, yaw]), useMaximalCoordinates=1,
                                 physicsClientId=c)
        self.world.add_body_kind(body, "obstacle")
        self.statics.append(Obstacle(body, x, y, yaw, length, width, height))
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
                self.put(w, w.pose())
                break

    # ---- stepping ------------------------------------------------------------------------------
    def put(self, actor, pose) -> None:
        """Set ``actor``'s pose now (x, y, yaw) and put its body there."""
        self.poses[actor.id] = pose
        self._stale[actor.id] = False
        self._place(actor, pose)

    def _place(self, actor, pose) -> None:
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
        self._cache = self._infos = None
        self.touched, self.contact_speed = set(), {}
        n = len(self.actors)
        pose0 = self.poses[:n].copy()
        cars = [a for a in self._cars if not a.hidden]
        peds = [a for a in self._peds if not a.hidden]
        ci = np.array([a.id for a in cars], int)
        pi = np.array([a.id for a in peds], int)
        nc, np2 = len(cars), 2 * len(peds)
        cc, cs = _cos_sin(pose0[ci, 2])
        pc, ps = _cos_sin(pose0[pi, 2])
        pv = np.array([a.v for a in peds], float)
        # every road user as a leader candidate: rows (x, y, speed along heading, cos yaw, sin yaw, half length);
        # a walker twice, where it is and where it will be in a second
        obs = np.zeros((nc + 1 + np2, 6))
        obs[:nc, :2] = pose0[ci, :2]
        obs[:nc, 2] = [a.v for a in cars]
        obs[:nc, 3], obs[:nc, 4] = cc, cs
        obs[:nc, 5] = [a.length / 2 for a in cars]
        obs[nc] = (sx, sy, sv, math.cos(syaw), math.sin(syaw), 0.5)
        obs[nc + 1::2, :2] = pose0[pi, :2]
        obs[nc + 2::2, 0] = pose0[pi, 0] + pv * pc
        obs[nc + 2::2, 1] = pose0[pi, 1] + pv * ps
        obs[nc + 1:, 3] = 1.0
        obs[nc + 1:, 5] = PED_RADIUS
        self._plan_cars(t, cars, obs)
        movers = np.empty((nc + 1, 4))
        movers[:, :2] = obs[: nc + 1, :2]
        movers[:, 2:] = obs[: nc + 1, 2:3] * obs[: nc + 1, 3:5]
        self._plan_walkers(t, dt, peds, movers, (sx, sy), pose0[pi], (pc, ps))
        was_hidden = np.array([a.hidden for a in self.actors], bool)
        s_before = np.array([a.s for a in self.actors], float)
        self._advance(dt)
        for a in self.actors:
            if a.hidden and not was_hidden[a.id] and getattr(a, "claim", None) is not None:
                # a car that has just left the world frees the junction it held (else the junction stays
                # held for good and every car behind waits at it until the episode times out)
                if self.claims.get(a.claim) == a.id:
                    del self.claims[a.claim]
                a.claim = None
        hidden = np.array([a.hidden for a in self.actors], bool)
        s_after = np.array([a.s for a in self.actors], float)
        moved = (s_after != s_before) | (hidden != was_hidden)
        pose1 = pose0.copy()
        pose1[moved] = self._poses_at(np.flatnonzero(moved))
        self.poses[:n] = pose1
        # one distance query: every actor's distance to the scooter at the start and the end of the step
        d = np.minimum(np.hypot(pose0[:, 0] - sx, pose0[:, 1] - sy), np.hypot(pose1[:, 0] - sx, pose1[:, 1] - sy))
        near = (d < NEAR_M) & ~hidden & ~was_hidden
        changed = (pose0 != pose1).any(axis=1) | (hidden != was_hidden) | self._stale[:n]
        # far actors' bodies follow at a coarser rate (nothing there can touch the scooter or meet a ray);
        # their planned poses stay exact, and a body is put where it belongs before it comes within COARSE_M
        self._step_no += 1
        coarse = (d >= COARSE_M) & (hidden == was_hidden) & (self._step_no % COARSE_EVERY != 0)
        place = changed & ~near & ~coarse
        self._stale[:n] = changed & ~near & coarse
        self._near, self._n = [self.actors[i] for i in np.flatnonzero(near)], substeps
        self._near_ids = np.flatnonzero(near)
        self._from, self._to = pose0[self._near_ids], pose1[self._near_ids]
        for i in np.flatnonzero(place):
            self._place(self.actors[i], tuple(pose1[i]))

    def _plan_cars(self, t: float, cars: list, obs: np.ndarray) -> None:
        """Set every car's acceleration for this step: the IDM for the free road and every leader at once
        (``kinematics.leader_accel``), then stop lines and junction turns car by car in id order."""
        if not cars:
            return
        for a in cars:
            if a.path.length < a.s + LOOKAHEAD_M + 10:  # (the test inline: a call per car per step cost more)
                a.path.extend_to(a.s + LOOKAHEAD_M + 10)
        nc = len(cars)
        rows = np.array([(a.s, a.v, a.length / 2) for a in cars], float)
        idm = np.array([a.idm.row() for a in cars], float)
        q, qs, k = pad_samples([a.path.sample(a.s, a.s + LOOKAHEAD_M) for a in cars])
        lateral = np.array([LEADER_LATERAL_M["vehicle"]] * nc + [LEADER_LATERAL_M["scooter"]]
                           + [LEADER_LATERAL_M["pedestrian"]] * (len(obs) - nc - 1))
        skip = np.zeros((nc, len(obs)), bool)
        skip[np.arange(nc), np.arange(nc)] = True
        skip[:, nc] = [a.ignore_scooter for a in cars]
        acc = np.minimum(idm_free(rows[:, 1], idm), leader_accel(rows, q, qs, k, obs, lateral, skip, idm))
        for a, acc_i in zip(cars, acc.tolist()):
            if not a.active:
                a.accel = 0.0
            elif a.forced_decel is not None:
                a.accel = -a.forced_decel
            else:
                a.accel = a.rules_accel(t, acc_i, self.lights, self.claims, self.scooter_claims)

    def _plan_walkers(self, t: float, dt: float, peds: list, movers: np.ndarray, scooter_xy: tuple,
                      pose: np.ndarray, heading: tuple[np.ndarray, np.ndarray]) -> None:
        """Set every walker's speed for this step; ``pose``: theirs now, one row each; ``heading``: (cos, sin)
        of their yaw."""
        if not peds:
            return
        dx, dy = scooter_xy[0] - pose[:, 0], scooter_xy[1] - pose[:, 1]
        c, s = heading
        along, lateral = dx * c + dy * s, np.abs(-dx * s + dy * c)
        in_way = ((along > 0.0) & (along < IN_THE_WAY_AHEAD_M) & (lateral < IN_THE_WAY_SIDE_M)).tolist()
        for a, blocked in zip(peds, in_way):
            if a.ready(t):
                a.choose_speed(dt, movers, blocked, scooter_xy)

    def _advance(self, dt: float) -> None:
        """Move every actor along its path by its speed (cars under their acceleration) over ``dt``."""
        cars = self._cars
        if cars:
            s = np.array([a.s for a in cars], float)
            v = np.array([a.v for a in cars], float)
            acc = np.array([a.accel for a in cars], float)
            still = np.array([a.hidden or not a.active for a in cars], bool)
            v1 = v + acc * dt
            braking = acc < 0
            # a car that stops within the step comes to rest, not back (np.errstate cost more than this step)
            stop_ds = np.where(braking, v * v / (2 * np.where(braking, -acc, 1.0)), 0.0)
            ds = np.where(v1 < 0.0, stop_ds, (v + v1) / 2 * dt)
            s1 = np.where(still, s, s + ds)
            v1 = np.where(still | (v1 < 0.0), 0.0, v1)
            for a, s_i, v_i in zip(cars, s1.tolist(), v1.tolist()):
                a.s, a.v = s_i, v_i
                if not a.hidden and a.active and a.end_s is not None and a.s >= a.end_s:
                    a.hidden = True
                    a.v = 0.0
        peds = self._peds
        if peds:
            s = np.array([a.s for a in peds], float)
            v = np.array([a.v for a in peds], float)
            end = np.array([a.end for a in peds], float)
            for a, s_i in zip(peds, np.minimum(s + v * dt, end).tolist()):
                a.s = s_i

    def _poses_at(self, ids: np.ndarray) -> np.ndarray:
        """(x, y, yaw) rows of actors ``ids`` at their arc length now. Scalar ``pose_on`` per actor: a bank of all
        polylines searched at once measured 282 us a step against 129 us for this at 30 actors (481 vs 426 at
        122): a bisect per actor is cheaper than the two dozen numpy calls that replace it."""
        return np.array([self.actors[i].pose() for i in ids.tolist()], float).reshape(-1, 3)

    def substep(self, k: int) -> None:
        if not self._near:
            return
        f = (k + 1) / self._n
        p0, p1 = self._from, self._to
        x = (p0[:, 0] + f * (p1[:, 0] - p0[:, 0])).tolist()
        y = (p0[:, 1] + f * (p1[:, 1] - p0[:, 1])).tolist()
        for a, xi, yi, yaw in zip(self._near, x, y, p1[:, 2].tolist()):
            self._place(a, (xi, yi, yaw))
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
            ids = np.array([a.id for a in shown], int)
            self._cache = (shown, self.poses[ids], np.array([a.v for a in shown], float),
                           np.array([a.kind == "vehicle" for a in shown], bool), ids)
        return self._cache

    def infos(self) -> list[dict]:
        """One dict per visible actor (rounded: infos repeat exactly run to run), built once a step: perception
        and the step's info both read it, and neither changes it."""
        if self._infos is None:
            self._infos = self._make_infos()
        return self._infos

    def _make_infos(self) -> list[dict]:
        shown, pose, v, _, _ = self._arrays()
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
        shown, pose, _, _, _ = self._arrays()
        if not shown:
            return []
        c, s = _cos_sin(pose[:, 2])
        c, s = c[:, None], s[:, None]
        hl = np.array([a.length / 2 for a in shown])[:, None] * _CORNERS[None, :, 0]
        hw = np.array([a.width / 2 for a in shown])[:, None] * _CORNERS[None, :, 1]
        xy = np.stack([pose[:, :1] + hl * c - hw * s, pose[:, 1:2] + hl * s + hw * c], axis=2)
        return list(xy)

    def circles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The actors as circles for conflict prediction: (actor ids, centres N x 2, velocities N x 2, radii);
        a car is three circles along its length."""
        shown, pose, v, car, ids = self._arrays()
        if not shown:
            z = np.zeros((0, 2))
            return np.zeros(0, int), z, z, np.zeros(0)
        offs = np.array([0.0, -1.5, 1.5])
        rep = np.where(car, 3, 1)
        idx = np.repeat(np.arange(len(shown)), rep)
        k = np.arange(len(idx)) - np.repeat(np.cumsum(rep) - rep, rep)
        c, s = np.cos(pose[idx, 2]), np.sin(pose[idx, 2])
        o = offs[k]
        xy = np.stack([pose[idx, 0] + o * c, pose[idx, 1] + o * s], axis=1)
        vel = np.stack([v[idx] * c, v[idx] * s], axis=1)
        rad = np.where(car[idx], 0.95, PED_RADIUS)
        return ids[idx], xy, vel, rad
