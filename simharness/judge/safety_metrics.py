"""Safety and comfort figures of one episode, from its recorded trace: time-to-collision with every actor,
clearance to pedestrians, near misses, hard brakes, comfort (nuPlan's car limits and a standing e-scooter rider's,
side by side) and the over-speed share.

Time-to-collision follows nuPlan's ``time_to_collision_within_bound``: at every step where the scooter moves
(> 5 mm/s), the scooter's box and each actor's box are projected forward at their current velocities,
orientations fixed, and the TTC is the first time on the grid 0.1, 0.2, ... < 3.0 s where the two boxes overlap
(inf when they never do). As there, an actor behind the scooter (more than 150 degrees off its heading) is not
counted, an actor the scooter hit at fault has TTC 0 at that step, and an actor it hit is dropped afterwards.
nuPlan keeps lateral actors only inside junctions or off the lanes; a trace has no lane context, so every
actor not behind the scooter counts (for a scooter crossing walkers come from the side). Box overlap is the
separating-axis test solved in closed form per axis, so the grid is never stepped: each (step, actor) pair
costs a few array operations.

Derivatives (longitudinal acceleration, jerk, yaw rate) use a 5-sample quadratic Savitzky-Golay filter, as
nuPlan's state extractors do; lateral acceleration is speed x yaw rate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ..world.kinematics import behind

TTC_STEP_S = 0.1
TTC_HORIZON_S = 3.0
STOPPED_SPEED_MPS = 5e-3  # nuPlan's "stopped" threshold: below it the scooter has no TTC
NEAR_MISS_TTC_S = 1.0
#: Dips of one actor's TTC under the near-miss threshold closer together than this are one encounter.
ENCOUNTER_GAP_S = 1.0
#: nuPlan's comfort bounds (ego_is_comfortable): longitudinal acceleration, |lateral acceleration|, |jerk|.
COMFORT_LIMITS = {"lon_accel_min": -4.05, "lon_accel_max": 2.40, "lat_accel_abs": 4.89, "lon_jerk_abs": 4.13}
#: A standing e-scooter rider's bounds. Braking: e-scooters brake clearly less than bicycles in field trials
#: (Dozza et al., J. Safety Research 84, 2023; Dozza, Violin and Rasch, J. Safety Research 81, 2022); 3.5 m/s^2
#: is the hard end of the 3-3.5 m/s^2 firm stop those trials describe (the default scooter's stop is 3).
#: Jerk: 4 m/s^3, just under nuPlan's car figure (a rider holding a handlebar is asked no more than a seated
#: passenger). Acceleration 2.5 and lateral 3 m/s^2: the scooter's own launch (2) and cornering (2.5) limits
#: plus the motion its deck adds over the commanded one. The exact numbers are this project's choice within
#: the range the studies describe; their texts were not at hand to quote.
SCOOTER_COMFORT_LIMITS = {"lon_accel_min": -3.5, "lon_accel_max": 2.5, "lat_accel_abs": 3.0, "lon_jerk_abs": 4.0}
COMFORT_PROFILES = {"nuplan": COMFORT_LIMITS, "scooter": SCOOTER_COMFORT_LIMITS}
#: A hard brake: a run of decelerations beyond nuPlan's comfortable limit, counted once per run.
HARD_BRAKE_MPS2 = 4.05
#: A harsh brake: a run of decelerations beyond what a standing rider can take (the scooter profile's bound).
#: The default scooter's stop brake (3 m/s^2) stays under it: a policy moves this figure only by what the
#: plant does with it (a collision, a ``sport`` scooter's 6 m/s^2 step), so read it beside stop-line overshoot.
HARSH_BRAKE_MPS2 = 3.5
OVERSPEED_TOLERANCE_KMH = 1.0
SAVGOL_WINDOW = 5
#: Actor kinds in the recorded arrays (column KIND).
ACTOR_KINDS = ("pedestrian", "vehicle")
#: The scooter's deck (length, width) when a trace has no footprint (ScooterSpec's defaults).
DEFAULT_FOOTPRINT = (1.0, 0.24)
#: Columns of one recorded actor row.
ID, KIND, X, Y, YAW, VX, VY, LENGTH, WIDTH = range(9)
ACTOR_COLUMNS = 9


def actor_rows(actors: Sequence[Mapping]) -> np.ndarray:
    """One step's ``info["actors"]`` as an (n, 9) float array (id, kind code, x, y, yaw, vx, vy, length, width)."""
    code = {k: float(i) for i, k in enumerate(ACTOR_KINDS)}
    rows = [(a["id"], code.get(a.get("kind"), 0.0), a["x"], a["y"], a.get("yaw", 0.0), a.get("vx", 0.0),
             a.get("vy", 0.0), a.get("length", 0.7), a.get("width", 0.7)) for a in actors]
    return np.array(rows, float).reshape(-1, ACTOR_COLUMNS)


@dataclass
class ActorTracks:
    """Every actor's state at every step, dense: (T, A) arrays, ``present`` False where an actor was absent."""

    ids: np.ndarray  # (A,) int
    kinds: np.ndarray  # (A,) int, index into ACTOR_KINDS
    present: np.ndarray  # (T, A) bool
    xy: np.ndarray  # (T, A, 2)
    yaw: np.ndarray  # (T, A)
    v: np.ndarray  # (T, A, 2)
    length: np.ndarray  # (T, A)
    width: np.ndarray  # (T, A)

    @classmethod
    def from_steps(cls, steps: Sequence[np.ndarray]) -> "ActorTracks":
        T = len(steps)
        counts = np.array([len(s) for s in steps], dtype=np.int64)
        rows = np.concatenate([np.asarray(s, float).reshape(-1, ACTOR_COLUMNS) for s in steps]) if T else \
            np.empty((0, ACTOR_COLUMNS))
        step = np.repeat(np.arange(T), counts)
        ids, col = np.unique(rows[:, ID].astype(np.int64), return_inverse=True)
        A = len(ids)
        kinds = np.zeros(A, np.int64)
        kinds[col] = rows[:, KIND].astype(np.int64)
        present = np.zeros((T, A), bool)
        present[step, col] = True

        def dense(c, fill=0.0):
            a = np.full((T, A), fill)
            a[step, col] = rows[:, c]
            return a

        xy = np.stack([dense(X), dense(Y)], -1)
        v = np.stack([dense(VX), dense(VY)], -1)
        return cls(ids, kinds, present, xy, dense(YAW), v, dense(LENGTH, 0.7), dense(WIDTH, 0.7))

    def tracks(self) -> dict[int, tuple[str, np.ndarray]]:
        """id -> (kind, (n, 2) positions where present), for plotting."""
        return {int(i): (ACTOR_KINDS[self.kinds[a]], self.xy[self.present[:, a], a])
                for a, i in enumerate(self.ids)}


def time_to_collision(t_ego: np.ndarray, xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray,
                      footprint: tuple[float, float], actors: ActorTracks, step_s: float = TTC_STEP_S,
                      horizon_s: float = TTC_HORIZON_S) -> np.ndarray:
    """(T, A) TTC in seconds on nuPlan's grid (inf: no overlap within the horizon, or not counted)."""
    T, A = actors.present.shape
    if A == 0 or T == 0:
        return np.full((T, A), np.inf)
    n_grid = len(np.arange(step_s, horizon_s, step_s))  # nuPlan's grid: step, 2 step, ... below the horizon
    ce, se = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    ca, sa = np.cos(actors.yaw), np.sin(actors.yaw)
    dx, dy = actors.xy[..., 0] - xy[:, None, 0], actors.xy[..., 1] - xy[:, None, 1]  # actor relative to scooter
    sx, sy = actors.v[..., 0] - speed[:, None] * ce, actors.v[..., 1] - speed[:, None] * se
    hl, hw = footprint[0] / 2, footprint[1] / 2
    hla, hwa = actors.length / 2, actors.width / 2
    cos_d = np.abs(ce * ca + se * sa)  # |cos| and |sin| of the heading difference
    sin_d = np.abs(se * ca - ce * sa)
    lo = np.zeros((T, A))
    hi = np.full((T, A), np.inf)
    # the four separating axes of two rectangles (the scooter's two, the actor's two) and both boxes' half
    # extents along each: overlap at time t iff |(d + s t) . axis| <= radius on all four
    for (ax, ay), radius in (((ce, se), hl + hla * cos_d + hwa * sin_d),
                             ((-se, ce), hw + hla * sin_d + hwa * cos_d),
                             ((ca, sa), hl * cos_d + hw * sin_d + hla),
                             ((-sa, ca), hl * sin_d + hw * cos_d + hwa)):
        c = dx * ax + dy * ay
        r = sx * ax + sy * ay
        inside = np.abs(c) <= radius
        moving = np.abs(r) > 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-radius - c) / r, (radius - c) / r
        lo = np.maximum(lo, np.where(moving, np.minimum(t1, t2), np.where(inside, -np.inf, np.inf)))
        hi = np.minimum(hi, np.where(moving, np.maximum(t1, t2), np.where(inside, np.inf, -np.inf)))
    k = np.maximum(np.ceil(lo / step_s - 1e-9), 1.0)  # first grid point inside the overlap interval
    hit = (k <= n_grid) & (k * step_s <= hi + 1e-9)
    ttc = np.where(hit, k * step_s, np.inf)
    # which actors count: present, not behind the scooter, while the scooter moves
    counted = actors.present & ~behind(dx, dy, ce, se) & (speed[:, None] > STOPPED_SPEED_MPS)
    return np.where(counted, ttc, np.inf)


def _contacts(t: np.ndarray, actors: ActorTracks, collisions: Sequence[Mapping]) -> dict[int, list[tuple[int, bool]]]:
    """actor column -> [(step, at fault)] of each counted collision with that actor."""
    col_of = {int(i): a for a, i in enumerate(actors.ids)}
    out: dict[int, list[tuple[int, bool]]] = {}
    for c in collisions:
        a = col_of.get(c.get("actor")) if c.get("actor") is not None else None
        if a is not None:
            k = int(min(np.searchsorted(t, float(c.get("t", 0.0)) - 1e-9), len(t) - 1))
            out.setdefault(a, []).append((k, bool(c.get("at_fault", True))))
    return out


def pedestrian_clearance(xy: np.ndarray, yaw: np.ndarray, footprint: tuple[float, float],
                         actors: ActorTracks) -> np.ndarray:
    """(T, A) gap in metres between the scooter's deck and each pedestrian's body (a disc of half its width);
    inf for vehicles and absent actors."""
    c, sn = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    dx, dy = actors.xy[..., 0] - xy[:, None, 0], actors.xy[..., 1] - xy[:, None, 1]
    qx = np.abs(dx * c + dy * sn) - footprint[0] / 2
    qy = np.abs(dy * c - dx * sn) - footprint[1] / 2
    gap = np.hypot(np.maximum(qx, 0), np.maximum(qy, 0)) - actors.width / 2
    ped = actors.present & (actors.kinds == ACTOR_KINDS.index("pedestrian"))[None, :]
    return np.where(ped, np.maximum(gap, 0.0), np.inf)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index pairs of the True runs of a 1-D mask."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def _derivative(y: np.ndarray, dt: float) -> np.ndarray:
    if len(y) >= SAVGOL_WINDOW:
        from scipy.signal import savgol_filter

        return savgol_filter(y, SAVGOL_WINDOW, 2, deriv=1, delta=dt)
    return np.gradient(y, dt) if len(y) > 1 else np.zeros_like(y)


def kinematics(t: np.ndarray, speed: np.ndarray, yaw: np.ndarray) -> dict[str, np.ndarray]:
    """Longitudinal acceleration and jerk, yaw rate and lateral acceleration per step."""
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.1
    dt = dt if dt > 0 else 0.1
    lon = _derivative(speed, dt)
    return {"lon_accel": lon, "lon_jerk": _derivative(lon, dt),
            "lat_accel": speed * _derivative(np.unwrap(yaw), dt)}


def _r(v: float, nd: int = 3) -> float | None:
    return None if not math.isfinite(v) else round(float(v), nd)


def episode_safety(trace, collisions: Sequence[Mapping] = ()) -> dict:
    """Every safety figure of one episode (JSON-ready; None where a figure has no value, e.g. no actors).

    ``trace`` is a ``scoring.Trace``; ``collisions`` its counted collisions (with ``at_fault`` and ``actor``)."""
    t = np.asarray(trace.t, float)
    T = len(t)
    speed = np.asarray(trace.speed, float)
    yaw = np.asarray(trace.yaw, float) if len(trace.yaw) == T else np.zeros(T)
    xy = np.stack([np.asarray(trace.x, float), np.asarray(trace.y, float)], -1).reshape(T, 2)
    foot = tuple(trace.footprint) if trace.footprint else DEFAULT_FOOTPRINT
    actors = ActorTracks.from_steps(trace.actors if len(trace.actors) == T else [np.empty((0, ACTOR_COLUMNS))] * T)
    limits = np.asarray([math.nan if v is None else v for v in trace.speed_limit_kmh], float)
    return (_actor_figures(t, xy, yaw, speed, foot, actors, collisions) | _motion_figures(t, speed, yaw)
            | _overspeed(t, speed, limits if len(limits) == T else np.full(T, math.nan)))


def _actor_figures(t, xy, yaw, speed, foot, actors: ActorTracks, collisions: Sequence[Mapping]) -> dict:
    """TTC (worst overall and per actor), near misses with their conflict points, pedestrian clearance."""
    ttc = time_to_collision(t, xy, yaw, speed, foot, actors)
    contacts = _contacts(t, actors, collisions)
    for a, hits in contacts.items():
        # nuPlan: an actor touched is dropped from that step on; an at-fault contact's own step has TTC 0
        ttc[min(k for k, _ in hits):, a] = np.inf
        for k, fault in hits:
            if fault:
                ttc[k, a] = 0.0
    near: list[dict] = []
    min_by_actor: dict[str, float | None] = {}
    for a in np.flatnonzero(np.isfinite(ttc).any(0)):
        min_by_actor[str(int(actors.ids[a]))] = _r(float(ttc[:, a].min()))
        idx = np.flatnonzero(ttc[:, a] < NEAR_MISS_TTC_S)
        for group in np.split(idx, np.flatnonzero(np.diff(t[idx]) > ENCOUNTER_GAP_S) + 1) if len(idx) else ():
            t0, t1 = t[group[0]], t[group[-1]]
            if any(t0 - TTC_STEP_S <= t[k] <= t1 + NEAR_MISS_TTC_S for k, _ in contacts.get(a, ())):
                continue  # the encounter ended in contact: a collision, not a near miss
            k = int(group[np.argmin(ttc[group, a])])
            tau = float(ttc[k, a])
            ego = xy[k] + tau * speed[k] * np.array([math.cos(yaw[k]), math.sin(yaw[k])])
            other = actors.xy[k, a] + tau * actors.v[k, a]
            cx, cy = (ego + other) / 2  # the conflict point: midway between the two projected centres
            near.append({"kind": "near_miss", "actor": int(actors.ids[a]), "with": ACTOR_KINDS[actors.kinds[a]],
                         "t": _r(t[k]), "ttc_s": _r(tau), "x": _r(cx), "y": _r(cy)})
    near.sort(key=lambda e: (e["t"], e["actor"]))
    gap = pedestrian_clearance(xy, yaw, foot, actors)
    return {
        "actors_seen": int(len(actors.ids)),
        "ttc_min_s": _r(float(ttc.min())) if ttc.size else None,
        "ttc_min_by_actor": min_by_actor,
        "near_misses": near,
        "near_misses_n": len(near),
        "near_misses_by_class": {k: sum(e["with"] == k for e in near) for k in ACTOR_KINDS},
        "pedestrian_clearance_min_m": _r(float(gap.min())) if gap.size else None,
    }


def _motion_figures(t, speed, yaw) -> dict:
    """Hard brakes (nuPlan) and harsh brakes (scooter), extreme accelerations and jerk, and the comfort verdict
    with the share of steps outside under each profile (``comfortable``: nuPlan's; ``comfortable_scooter``).
    A policy moves them by how it brakes and turns: braking late and hard, or weaving between actions."""
    if not len(t):
        return {"hard_brakes_n": 0, "harsh_brakes_n": 0, "comfortable": True, "uncomfortable_pct": 0.0,
                "comfortable_scooter": True, "uncomfortable_scooter_pct": 0.0}
    kin = kinematics(t, speed, yaw)
    lon, jerk, lat = kin["lon_accel"], kin["lon_jerk"], kin["lat_accel"]

    def outside(lim):
        return ((lon < lim["lon_accel_min"]) | (lon > lim["lon_accel_max"]) | (np.abs(lat) > lim["lat_accel_abs"])
                | (np.abs(jerk) > lim["lon_jerk_abs"]))

    car, rider = outside(COMFORT_LIMITS), outside(SCOOTER_COMFORT_LIMITS)
    return {
        "hard_brakes_n": len(_runs(lon < -HARD_BRAKE_MPS2)),
        "harsh_brakes_n": len(_runs(lon < -HARSH_BRAKE_MPS2)),
        "lon_accel_min_mps2": _r(float(lon.min())),
        "lon_accel_max_mps2": _r(float(lon.max())),
        "lon_jerk_max_abs_mps3": _r(float(np.abs(jerk).max())),
        "lat_accel_max_abs_mps2": _r(float(np.abs(lat).max())),
        "comfortable": bool(not car.any()),
        "uncomfortable_pct": _r(100.0 * float(car.mean())),
        "comfortable_scooter": bool(not rider.any()),
        "uncomfortable_scooter_pct": _r(100.0 * float(rider.mean())),
    }


def _overspeed(t, speed, limits_kmh) -> dict:
    """Share of the time (where a limit was known) spent above it by more than the tolerance, and the worst excess."""
    known = np.isfinite(limits_kmh)
    if not known.any():
        return {"overspeed_pct": None}
    dt = np.diff(t, prepend=t[0])
    kmh = speed * 3.6
    total = float(dt[known].sum())
    over = known & (kmh > limits_kmh + OVERSPEED_TOLERANCE_KMH)
    return {"overspeed_pct": _r(100.0 * float(dt[over].sum()) / total) if total > 0 else 0.0,
            "overspeed_max_kmh": _r(max(0.0, float(np.max(kmh[known] - limits_kmh[known]))))}


def aggregate_safety(episodes: Sequence[Mapping], km: float) -> dict:
    """Suite-level safety figures from the per-episode ``safety`` dicts: worst TTC and clearance, near misses and
    hard brakes (nuPlan) and harsh brakes (scooter) per km, share of comfortable episodes under each profile, worst
    jerk and lateral acceleration."""
    eps = [e for e in episodes if e]
    if not eps:
        return {}

    def worst(key, fn=min):
        vals = [e[key] for e in eps if e.get(key) is not None]
        return fn(vals) if vals else None

    def per_km(n):
        return round(n / km, 4) if km > 0 else None

    near = sum(int(e.get("near_misses_n", 0)) for e in eps)
    by_class = {k: sum(int((e.get("near_misses_by_class") or {}).get(k, 0)) for e in eps) for k in ACTOR_KINDS}
    brakes = sum(int(e.get("hard_brakes_n", 0)) for e in eps)
    # Episodes scored before the scooter profile existed have no scooter verdict: its figures are then None.
    rider = [e for e in eps if "comfortable_scooter" in e]
    harsh = sum(int(e.get("harsh_brakes_n", 0)) for e in rider)
    over = [e["overspeed_pct"] for e in eps if e.get("overspeed_pct") is not None]
    return {
        "ttc_min_s": worst("ttc_min_s"),
        "pedestrian_clearance_min_m": worst("pedestrian_clearance_min_m"),
        "near_misses": near,
        "near_misses_per_km": per_km(near),
        "near_misses_by_class": by_class,
        "near_misses_per_km_by_class": {k: per_km(n) for k, n in by_class.items()},
        "hard_brakes": brakes,
        "hard_brakes_per_km": per_km(brakes),
        "comfortable_pct": round(100.0 * sum(bool(e.get("comfortable", True)) for e in eps) / len(eps), 3),
        "harsh_brakes": harsh if rider else None,
        "harsh_brakes_per_km": per_km(harsh) if rider else None,
        "comfortable_scooter_pct": (round(100.0 * sum(bool(e["comfortable_scooter"]) for e in rider) / len(rider), 3)
                                    if rider else None),
        "uncomfortable_mean_pct": round(sum(float(e.get("uncomfortable_pct") or 0.0) for e in eps) / len(eps), 3),
        "lon_jerk_max_abs_mps3": worst("lon_jerk_max_abs_mps3", max),
        "lat_accel_max_abs_mps2": worst("lat_accel_max_abs_mps2", max),
        "lon_accel_min_mps2": worst("lon_accel_min_mps2"),
        "overspeed_mean_pct": round(sum(over) / len(over), 3) if over else None,
    }
