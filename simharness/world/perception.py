"""What the scooter's own detector and tracker deliver: the actors it can see, late, noisy and partly hidden.

Every control step an actor is a *candidate* when it lies within ``range_m`` of the sensor and within the
``fov_deg`` cone about the heading (checked in numpy before any ray is cast). Each candidate is then checked
for line of sight with one PyBullet ``rayTestBatch`` for the whole step: ``rays`` rays from the sensor at
``height_m`` to points across the actor at ``aim_height_m`` (clamped below its top); it is *visible* when one
of them reaches it first, so buildings, parked cars and other actors hide what is behind them. A visible
actor is *detected* unless it is missed (probability ``miss_prob``); a detection is its true position plus
Gaussian noise of ``sigma_m + sigma_rel * distance`` per axis (monocular range error grows with range).

Tracks (one per actor id: association is taken as solved) follow an alpha-beta filter (``alpha``, ``beta``) at
the control rate, the presets' ``tracker``. (Steady-state Kalman gains for this noise, Kalata's tracking index,
smooth a walker's speed but lag its start: the expert's rule on such tracks hit 4-8 of 20 crossing walkers,
against 3 with these. A two-point start, the velocity of the first two fixes, is 15 m/s of noise at 1 m and
10 Hz.) A car's track keeps the forward part of its velocity along its heading (the detector's box gives it; cars
do not move sideways, and in traffic they do not reverse: no car in the simulation does). The backward half of the
noise is what a scooter queued behind a car cannot live with: a car standing 16 m ahead in its lane is tracked at
2.2 m/s (1 sigma) along its heading with the ``camera`` preset, and a track reversing at 2 m/s closes 8 m within the
yielding rule's 4 s horizon. Where the camera bundle stood behind such a car in busy traffic
(``lead_vehicle_brake-t1001-r00``), the rule on its tracks asked to stop on 32 of 106 frames, none once the track
moved forward only, and the bundle, trained on that coin flip, had stood there for good. Only what is reported is
clamped; the filter keeps its own signed velocity, so what the noise adds in a car's direction of travel is exactly
as before and a crossing or oncoming car's track is as conservative (clamping the filter's state fed back: a
standing car's P(v > 2 m/s) rose from 0.19 to 0.29, and the expert's held rule stood for good behind a standing car
in a busy ``oncoming_left_turn`` episode it finishes either way). A track is reported once it has
``confirm_hits`` detections (track start-up delay) and dropped after ``coast_frames`` frames without one, during
which it coasts on its velocity. A spec with no noise reports the true position and velocity of every confirmed
track.

``memory_frames`` (20 frames, 2 s, in ``camera`` and ``degraded``) lets a confirmed track that may have left the
field of view, within range, coast that many frames instead: out of view, a missing detection is no evidence that
the actor has gone. A tracker knows its own field of view, but its track is no better known than the detector's
noise, so a track counts as possibly out of view when it is predicted beyond the cone's edge or within
``EDGE_SIGMAS`` (2) of that noise, at its range, inside it; deeper inside, where the camera would see it, a missing
detection stands for a hidden or gone actor and the usual coast stands. It is for the walker the scooter passes
close by, who leaves a forward camera's view beside it: turning at a crosswalk (``pedestrian_crossing-t1001-r00``)
the camera bundle slowed for a walker 3.4 m off, who left the 60 degree half-angle while her track was predicted
2.1 m beside the scooter, just inside it; the track was dropped after the usual 3 frames and the scooter pulled
away into her. Memory of the cone alone (the first form of this field, off in the presets) did not keep her; the
band does, and the same bundle waits for her.

``tracker = "imm"`` (a file's choice) is an interacting multiple model filter that weighs "standing" against "moving
at a near-constant velocity" (``world.tracking``: ``accel_sigma`` for walkers, ``car_accel_sigma`` for cars,
``start_prob``, ``stop_prob``). It reports a standing walker at ~0.2 m/s where the alpha-beta filter reports
1.7-2.4 m/s of noise, but it sees a walker set off ~1 s late, and on the ``camera`` detector that costs more than
the noise: the expert's held rule on its tracks hit 7 of 20 timed crossing walkers (0 with alpha-beta) and fell
from 95.8 % to 82.5 % success on the 120-episode perceived suite. The noise is conservative: it makes the rule
yield to every walker near the path, including the one about to step out.

The noise and the misses come from the episode's own generator with a fixed number of draws per frame (one
pair of normals and one uniform per actor of the episode, seen or not), so a run repeats exactly whatever
the worker count.

Presets (``PERCEPTION_PRESETS``):
- ``ideal``: every actor in line of sight within 40 m all round, exact, confirmed at once.
- ``camera``: a forward camera with a 2D detector and monocular range: 120 degree FOV (a wide automotive front
  camera), 25 m range (a 0.7 m wide pedestrian spans ~12 px at 25 m in a 1280 px, 120 degree image: near the
  small-scale end of the Caltech benchmark, where Dollár et al., "Pedestrian Detection: An Evaluation of the
  State of the Art", TPAMI 2012, find detection "disappointing at low resolutions and for partially occluded
  pedestrians"), 7 % missed detections (about the best log-average miss rate reported on CityPersons'
  validation set, ~7 %; a deployed edge detector does no better), 0.3 m + 4 % of the range per axis
  (monocular depth error grows with distance: ~1.3 m at 25 m), 3 detections (0.3 s at 10 Hz) to start a
  track. Occlusion is not a figure here: line of sight decides it.
- ``degraded``: dusk or rain: 90 degrees, 15 m, 20 % misses, 0.5 m + 8 %, 5 detections to start a track.
- ``surround``: the ``camera`` detector on cameras that see all round (three such 120 degree cameras), every other
  figure the same. A single forward camera cannot see a car that crosses the scooter's path on a collision course:
  on a collision course the bearing stays constant, at atan(v_car / v_scooter) for perpendicular paths, which is
  beyond the camera's 60 degree half-angle whenever the car is more than 1.7 times faster (a red-light runner
  at 8.6 m/s against a scooter at 1.6-2.8 m/s held 77 degrees far out and 61-65 degrees 9-11 m away, and came into
  view 7 m away). On the perceived suite's red-light runners the expert's held rule had 4 of 20 at fault with
  ``camera`` and 2 with ``surround``.
"""
from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import numpy as np

from . import tracking
from .vehicles import CAR_HEIGHT
from .walkers import PED_HEIGHT

#: Where the camera sits on the scooter: ahead of the deck centre (m).
SENSOR_AHEAD_M = 0.3
#: A track predicted within this many sigmas of the detector's noise of the field of view's edge may have left it.
EDGE_SIGMAS = 2.0
_HEIGHT = {"pedestrian": PED_HEIGHT, "vehicle": CAR_HEIGHT}
TRACKERS = ("alpha_beta", "imm")


def sensor_view(spec: "PerceptionSpec", x: float, y: float, yaw: float, points: np.ndarray):
    """Where ``points`` (N x 2, world m) lie from the sensor of a scooter at (x, y, yaw): ``(origin, offsets,
    distances, in_cone)``, ``in_cone`` True within ``spec.fov_deg / 2`` of the heading (1e-9 degrees of tolerance
    at the edge). The one field-of-view test: what the detector may see (``Perception.visible``), and the edge from
    which a track's memory band is measured (``Perception._coast_limit``)."""
    c, si = math.cos(yaw), math.sin(yaw)
    origin = (x + SENSOR_AHEAD_M * c, y + SENSOR_AHEAD_M * si)
    d = np.asarray(points, float) - origin
    dist = np.hypot(d[:, 0], d[:, 1])
    bearing = _bearing_deg(d, c, si)
    return origin, d, dist, bearing <= spec.fov_deg / 2 + 1e-9


def _bearing_deg(offsets: np.ndarray, c: float, si: float) -> np.ndarray:
    """Unsigned bearing (degrees) of sensor-relative ``offsets`` from a heading of cosine ``c``, sine ``si``."""
    return np.degrees(np.abs(np.arctan2(offsets[:, 1] * c - offsets[:, 0] * si,
                                        offsets[:, 0] * c + offsets[:, 1] * si)))


@dataclass(frozen=True)
class PerceptionSpec:
    """One detector + tracker model (SI units, angles in degrees)."""

    fov_deg: float = 120.0
    range_m: float = 25.0
    height_m: float = 1.2  # the sensor above the ground
    aim_height_m: float = 1.0  # rays aim here on each actor (at most 0.1 m under its top)
    rays: int = 3  # rays per candidate, spread across its width
    occlusion: bool = True
    miss_prob: float = 0.07
    sigma_m: float = 0.3
    sigma_rel: float = 0.04
    confirm_hits: int = 3
    coast_frames: int = 3
    #: Frames a confirmed track coasts once it may have left the field of view (predicted beyond the FOV's edge or
    #: within EDGE_SIGMAS of the noise inside it, within range), instead of ``coast_frames``: out of view, no
    #: detection is no evidence that it has gone. 0 here (a file's choice); 20 in the forward-camera presets.
    memory_frames: int = 0
    tracker: str = "alpha_beta"  # or "imm" (world.tracking)
    alpha: float = 0.5  # alpha_beta's gains
    beta: float = 0.2
    accel_sigma: float = 2.0  # imm: a walker's white-noise acceleration (m/s^2)
    car_accel_sigma: float = 3.0  # imm: a car's
    start_prob: float = 0.05  # imm: the chance per frame that a standing actor sets off
    stop_prob: float = 0.01  # imm: that a moving one stops

    def __post_init__(self):
        if not 0 < self.fov_deg <= 360:
            raise ValueError(f"fov_deg must be in (0, 360], got {self.fov_deg}")
        for k in ("range_m", "height_m", "aim_height_m"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k} must be > 0, got {getattr(self, k)}")
        for k in ("sigma_m", "sigma_rel"):
            if not getattr(self, k) >= 0:
                raise ValueError(f"{k} must be >= 0, got {getattr(self, k)}")
        if not 0 <= self.miss_prob < 1:
            raise ValueError(f"miss_prob must be in [0, 1), got {self.miss_prob}")
        if self.rays < 1 or self.confirm_hits < 1 or self.coast_frames < 0 or self.memory_frames < 0:
            raise ValueError("rays and confirm_hits must be >= 1, coast_frames and memory_frames >= 0")
        if self.tracker not in TRACKERS:
            raise ValueError(f"tracker must be one of {', '.join(TRACKERS)}, got {self.tracker!r}")
        if not (self.accel_sigma > 0 and self.car_accel_sigma > 0 and 0 < self.start_prob < 1
                and 0 < self.stop_prob < 1):
            raise ValueError("need accel_sigma, car_accel_sigma > 0 and start_prob, stop_prob in (0, 1)")
        if not (0 < self.alpha <= 1 and 0 <= self.beta <= 2):
            raise ValueError(f"need 0 < alpha <= 1 and 0 <= beta <= 2, got {self.alpha}, {self.beta}")

    def sigma_at(self, distance):
        """The detector's position noise (m, 1 sigma per axis) at ``distance`` m (a float or an array)."""
        return self.sigma_m + self.sigma_rel * distance

    @property
    def exact(self) -> bool:
        """No position noise: tracks report the true state."""
        return self.sigma_m == 0 and self.sigma_rel == 0

    def to_dict(self) -> dict:
        return asdict(self)


PERCEPTION_PRESETS: dict[str, PerceptionSpec] = {
    "ideal": PerceptionSpec(fov_deg=360.0, range_m=40.0, miss_prob=0.0, sigma_m=0.0, sigma_rel=0.0,
                            confirm_hits=1, coast_frames=0),
    "camera": PerceptionSpec(memory_frames=20),
    "degraded": PerceptionSpec(fov_deg=90.0, range_m=15.0, miss_prob=0.2, sigma_m=0.5, sigma_rel=0.08,
                               confirm_hits=5, coast_frames=3, memory_frames=20),
    "surround": PerceptionSpec(fov_deg=360.0),
}
DEFAULT_PERCEPTION = "camera"


@dataclass
class Track:
    """One perceived actor: filtered position and velocity, and how it came to be reported."""

    id: int
    kind: str
    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0
    yaw: float = 0.0
    length: float = 0.7
    width: float = 0.7
    hits: int = 1
    missed: int = 0
    #: The alpha-beta filter's own velocity; ``vx, vy`` are what is reported, for a car the forward part of it.
    fvx: float = 0.0
    fvy: float = 0.0
    imm: tuple | None = None  # the imm tracker's (x (2, 4), P (2, 4, 4), mu (2,)): world.tracking

    def corners(self, t_ahead: float = 0.0) -> np.ndarray:
        """The footprint's four world-frame corners, ``t_ahead`` seconds along its velocity."""
        x, y = self.x + self.vx * t_ahead, self.y + self.vy * t_ahead
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        hl, hw = self.length / 2, self.width / 2
        return np.array([(x + dx * c - dy * s, y + dx * s + dy * c)
                         for dx, dy in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))])


def _forward(tr: Track, vx: float, vy: float) -> tuple[float, float]:
    """The velocity ``tr`` reports for a filter velocity (vx, vy): a car's only when it points forward along the
    car's heading (cars do not reverse), else (0, 0); a walker's as it is. The filter keeps its own: clamping
    its state would bias it forward and fatten the forward tail of the noise (a standing car's P(v > 2 m/s) went
    from 0.19 to 0.29), so only what is reported is clamped."""
    if tr.kind == "vehicle" and vx * math.cos(tr.yaw) + vy * math.sin(tr.yaw) < 0.0:
        return 0.0, 0.0
    return vx, vy


@functools.lru_cache(maxsize=8)
def _ray_offsets(rays: int) -> tuple[float, ...]:
    """Where a target's rays aim across it, as fractions of its half width (np.linspace each frame cost more
    than the rays' geometry)."""
    return tuple(np.linspace(-0.8, 0.8, rays).tolist()) if rays > 1 else (0.0,)


class Perception:
    """``spec``'s detector and tracker on one episode: ``reset(rng)``, then ``update`` once per control step."""

    def __init__(self, spec: PerceptionSpec = PerceptionSpec()):
        self.spec = spec
        self.rng = np.random.default_rng(0)
        self.tracks: dict[int, Track] = {}
        self.reported: list[Track] = []
        self.visible_ids: set[int] = set()  # in line of sight this step (before misses)
        self.detections: dict[int, tuple[float, float]] = {}  # this step's noisy positions, by actor id
        self.rays_cast = 0  # this step's
        self._imm_dt, self._imm_cache = None, None
        self._pose = (0.0, 0.0, 0.0)  # the scooter's (x, y, yaw) this step

    def reset(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.tracks, self.reported, self.visible_ids, self.detections = {}, [], set(), {}

    def visible(self, world, traffic, x: float, y: float, yaw: float) -> list[dict]:
        """The actors (``Traffic.infos`` rows) in line of sight from a scooter at (x, y, yaw): one ``rayTestBatch``
        for every candidate within the field of view and range, none cast when there is no candidate."""
        s = self.spec
        shown = traffic.infos()
        self.rays_cast = 0
        if not shown:
            return []
        pose = np.array([(a["x"], a["y"]) for a in shown], float)
        (ox, oy), d, dist, in_cone = sensor_view(s, x, y, yaw, pose)
        cand = np.flatnonzero((dist <= s.range_m) & in_cone)
        if not len(cand) or not s.occlusion:
            return [shown[i] for i in cand]
        frm, to = [], []
        offs = _ray_offsets(s.rays)
        for i in cand:
            a = shown[i]
            ux, uy = d[i] / max(dist[i], 1e-6)
            half = 0.5 * min(a["width"], a["length"])  # across the line of sight: the narrow side stays inside it
            z = min(s.aim_height_m, _HEIGHT[a["kind"]] - 0.1)
            for o in offs:
                frm.append([ox, oy, s.height_m])
                to.append([pose[i, 0] - uy * o * half, pose[i, 1] + ux * o * half, z])
        hits = world.p.rayTestBatch(frm, to, numThreads=1, physicsClientId=world.client)
        self.rays_cast = len(frm)
        owner = traffic.actor_of_body
        keep = []
        for k, i in enumerate(cand):
            for h in hits[k * s.rays:(k + 1) * s.rays]:
                # reached it, or nothing on the way (the ray ends inside it, so a miss is a graze of its edge)
                if h[0] < 0 or owner.get(h[0]) == shown[i]["id"] or h[0] == world.scooter.body:
                    keep.append(i)
                    break
        return [shown[i] for i in keep]

    def update(self, world, traffic, x: float, y: float, yaw: float, dt: float) -> list[Track]:
        """This step's reported tracks (confirmed, detected now or coasting), in actor id order."""
        s, rng = self.spec, self.rng
        n = len(traffic.actors)
        noise = rng.standard_normal((n, 2))  # drawn for every actor every frame: the stream never shifts
        lost = rng.random(n) < s.miss_prob
        seen = self.visible(world, traffic, x, y, yaw) if n else []
        self.visible_ids = {a["id"] for a in seen}
        detected: dict[int, tuple] = {}
        for a in seen:
            aid = a["id"]
            if lost[aid]:
                continue
            sig = s.sigma_at(math.hypot(a["x"] - x, a["y"] - y))
            detected[aid] = (a, a["x"] + sig * noise[aid, 0], a["y"] + sig * noise[aid, 1])
        self.detections = {k: (v[1], v[2]) for k, v in detected.items()}
        self._pose = (x, y, yaw)
        if s.tracker == "imm":
            self._imm_step(detected, x, y, dt)
        else:
            self._alpha_beta_step(detected, dt)
        if s.exact:
            for aid, (a, zx, zy) in detected.items():
                tr = self.tracks[aid]
                tr.x, tr.y, tr.vx, tr.vy = zx, zy, a["vx"], a["vy"]
                tr.fvx, tr.fvy = tr.vx, tr.vy
        self.reported = [self.tracks[k] for k in sorted(self.tracks) if self.tracks[k].hits >= s.confirm_hits]
        return self.reported

    def _alpha_beta_step(self, detected: dict, dt: float) -> None:
        """Predict every track on its velocity, correct the detected ones by the alpha-beta gains."""
        s = self.spec
        for tid in list(self.tracks):
            tr = self.tracks[tid]
            tr.x += tr.fvx * dt
            tr.y += tr.fvy * dt
            if tid not in detected:
                tr.missed += 1
                if tr.missed > self._coast_limit(tr):
                    del self.tracks[tid]
        for aid, (a, zx, zy) in detected.items():
            tr, ayaw = self.tracks.get(aid), a["yaw"]
            if tr is None:
                self.tracks[aid] = tr = Track(aid, a["kind"], zx, zy, yaw=ayaw, length=a["length"], width=a["width"])
            else:
                rx, ry = zx - tr.x, zy - tr.y
                tr.x += s.alpha * rx
                tr.y += s.alpha * ry
                tr.fvx += s.beta * rx / dt
                tr.fvy += s.beta * ry / dt
                tr.hits += 1
                tr.missed = 0
                tr.yaw = ayaw
                if tr.kind == "vehicle":  # a car moves along its heading (the detector's box gives it): keep that part
                    c, si = math.cos(ayaw), math.sin(ayaw)
                    along = tr.fvx * c + tr.fvy * si
                    tr.fvx, tr.fvy = along * c, along * si
            tr.vx, tr.vy = _forward(tr, tr.fvx, tr.fvy)

    def _imm_step(self, detected: dict, x: float, y: float, dt: float) -> None:
        """Predict every track, update the detected ones, drop those that coasted too long: all tracks at once."""
        s = self.spec
        F, Q = self._imm_matrices(dt)
        M = tracking.switch_matrix(s.start_prob, s.stop_prob)
        old = list(self.tracks.values())
        if old:
            xp, Pp, cbar = tracking.predict(np.stack([t.imm[0] for t in old]), np.stack([t.imm[1] for t in old]),
                                            np.stack([t.imm[2] for t in old]), F, np.stack([Q[t.kind] for t in old]), M)
            hit = np.array([t.id in detected for t in old])
            mu = cbar.copy()  # a frame without a detection only predicts
            if hit.any():
                z = np.array([detected[t.id][1:] for t in old if t.id in detected])
                r = self._variance(z[:, 0], z[:, 1], x, y)
                xp[hit], Pp[hit], mu[hit] = tracking.update(xp[hit], Pp[hit], cbar[hit], z, r)
            for k, t in enumerate(old):
                if t.kind == "vehicle" and hit[k]:  # a car moves along its heading (the detector's box gives it)
                    u = np.array([np.cos(detected[t.id][0]["yaw"]), np.sin(detected[t.id][0]["yaw"])])
                    xp[k, :, 2:] = np.outer(xp[k, :, 2:] @ u, u)
            est = tracking.combine(xp, mu)
            for k, t in enumerate(old):
                t.imm = (xp[k], Pp[k], mu[k])
                t.x, t.y, vx, vy = (float(v) for v in est[k])
                if hit[k]:
                    t.hits, t.missed, t.yaw = t.hits + 1, 0, detected[t.id][0]["yaw"]
                t.vx, t.vy = _forward(t, vx, vy)
                if not hit[k]:
                    t.missed += 1
                    if t.missed > self._coast_limit(t):
                        del self.tracks[t.id]
        for aid, (a, zx, zy) in detected.items():
            if aid not in self.tracks:
                r = float(self._variance(zx, zy, x, y))
                self.tracks[aid] = Track(aid, a["kind"], zx, zy, yaw=a["yaw"], length=a["length"], width=a["width"],
                                         imm=tracking.new_state(zx, zy, r, tracking.INIT_SPEED[a["kind"]]))

    def _coast_limit(self, tr: Track) -> int:
        """How many frames ``tr`` may coast: ``memory_frames`` for a confirmed track that may have left the field of
        view (within range) from this step's pose, else ``coast_frames``. It may have left when its predicted
        position lies beyond the cone's edge or within ``EDGE_SIGMAS`` of the detector's noise at its range inside it
        (the track's own position is no better known than that)."""
        s = self.spec
        if not s.memory_frames or tr.hits < s.confirm_hits or s.fov_deg >= 360.0:
            return s.coast_frames
        x, y, yaw = self._pose
        _, d, dist, in_cone = sensor_view(s, x, y, yaw, np.array([[tr.x, tr.y]]))
        inside_by = math.radians(s.fov_deg / 2 - float(_bearing_deg(d, math.cos(yaw), math.sin(yaw))[0]))
        near_edge = dist[0] * math.sin(min(inside_by, math.pi / 2)) < EDGE_SIGMAS * s.sigma_at(dist[0])
        out_of_view = (not in_cone[0] or near_edge) and dist[0] <= s.range_m
        return max(s.memory_frames, s.coast_frames) if out_of_view else s.coast_frames

    def _variance(self, zx, zy, x: float, y: float):
        """The imm tracker's measurement variance per axis for detections at (zx, zy) from the scooter at (x, y):
        the detector's noise at the detection's own range (floats or arrays)."""
        return self.spec.sigma_at(np.hypot(zx - x, zy - y)) ** 2 + 1e-9

    def _imm_matrices(self, dt: float):
        """(F, {kind: Q}) for this step's dt, cached."""
        if self._imm_dt != dt:
            F, qp = tracking.model_matrices(dt, self.spec.accel_sigma)
            _, qc = tracking.model_matrices(dt, self.spec.car_accel_sigma)
            self._imm_cache, self._imm_dt = (F, {"pedestrian": qp, "vehicle": qc}), dt
        return self._imm_cache

    def circles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The reported tracks as circles for the yielding rule, as ``Traffic.circles`` gives the true actors."""
        tr = self.reported
        if not tr:
            z = np.zeros((0, 2))
            return np.zeros(0, int), z, z, np.zeros(0)
        ids, xy, vel, rad = [], [], [], []
        for t in tr:
            if t.kind == "vehicle":
                c, s = math.cos(t.yaw), math.sin(t.yaw)
                for o in (0.0, -1.5, 1.5):
                    ids.append(t.id)
                    xy.append((t.x + o * c, t.y + o * s))
                    vel.append((t.vx, t.vy))
                    rad.append(0.95)
            else:
                ids.append(t.id)
                xy.append((t.x, t.y))
                vel.append((t.vx, t.vy))
                rad.append(0.35)
        return np.array(ids), np.array(xy, float), np.array(vel, float), np.array(rad, float)

    def infos(self) -> list[dict]:
        """The reported tracks for ``info["tracks"]`` (rounded: infos repeat exactly run to run)."""
        return [{"id": t.id, "kind": t.kind, "x": round(t.x, 3), "y": round(t.y, 3), "vx": round(t.vx, 3),
                 "vy": round(t.vy, 3)} for t in self.reported]
