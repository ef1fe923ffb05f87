"""Localization error: the pose the planner and the renderer use is the true pose seen through a GNSS
receiver model, optionally fused with wheel odometry and the IMU's yaw rate.

The receiver delivers fixes at ``fix_hz``. A fix is the true position plus white noise (``sigma_m`` per
axis), a Gauss–Markov bias (``bias_sigma_m`` per axis, correlation time ``bias_tau_s``) and, now and then,
a multipath jump (``jump_m`` in a random direction, held ``jump_s``); its heading is the true yaw plus
white noise (``heading_sigma_deg``). A fix is lost with an outage that starts with probability
``dropout_prob`` per fix and lasts ``dropout_s``. Between fixes the ``raw`` localizer holds the last fix
(``between_fixes = "hold"``) or dead-reckons from it with odometry (``"dead-reckon"``); the ``fused``
localizer is an EKF over (x, y, yaw) predicted by odometry every control step and corrected by every fix
that passes a chi-square gate (which is what throws most multipath jumps away); the ``map-matched``
localizer is the runtime's particle filter (``edgebc.runtime.localization``), the same inputs plus the
town's lanes, handed to it as the plain arrays a scooter would load from its map file; ``map-matched+lane``
is that filter with a forward camera's lane readings too (``LaneCamera``: the offset from the lane centre, the
heading to the lane, where the markings end ahead), which observe what the fixes cannot.

Odometry: wheel speed with a relative error ``odo_speed_sigma`` and a gyro with white noise
``gyro_sigma_dps``, the sensors a scooter's controller already reads. Judging never sees any of this.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from edgebc.runtime.localization import (
    MAP_MATCHED_METHODS,
    LaneMap,
    LaneReading,
    LocalizationError,
    MapMatchConfig,
    MapMatcher,
)

#: The localizers a spec may name. ``map-matched+lane`` is ``map-matched`` with the lane camera's readings too.
LOCALIZERS = ("raw", "fused", *MAP_MATCHED_METHODS)
#: 2 degrees of freedom, p = 0.999: a fix further than this (in Mahalanobis distance^2) from the
#: prediction is a jump, not information.
_GATE_CHI2 = 13.8
#: Wheel slip and lean the odometry model ignores, as a position random walk (m/s): without it an RTK-grade
#: filter trusts its prediction so much that the gate throws good fixes away.
_SLIP_MPS = 0.3


@dataclass(frozen=True)
class LocalizationSpec:
    """One localization error model (SI units, angles in degrees); every field 0 is the true pose."""

    sigma_m: float = 0.0
    bias_sigma_m: float = 0.0
    bias_tau_s: float = 30.0
    heading_sigma_deg: float = 0.0
    fix_hz: float = 10.0
    between_fixes: str = "hold"  # hold | dead-reckon
    dropout_prob: float = 0.0  # per fix: an outage starts
    dropout_s: float = 0.0
    jump_prob: float = 0.0  # per fix: a multipath jump starts
    jump_m: float = 0.0
    jump_s: float = 0.0
    localizer: str = "raw"  # raw | fused | map-matched | map-matched+lane
    odo_speed_sigma: float = 0.02  # relative
    gyro_sigma_dps: float = 0.3
    #: The lane camera (``map-matched+lane`` only): offset from the lane centre and heading to the lane, 1 sigma;
    #: readings per second; the share of frames with no reading (glare, a worn marking, a car over the line);
    #: the share read off the wrong line (the offset then a lane width out).
    lane_cam_sigma_m: float = 0.15
    lane_cam_heading_deg: float = 1.5
    lane_cam_hz: float = 10.0
    lane_cam_miss_prob: float = 0.1
    lane_cam_wrong_prob: float = 0.02
    #: The range to where the lane's markings end (the junction mouth): read within this distance, 1 sigma this
    #: plus this share of the range, times a scale error drawn per episode (the camera's pitch).
    lane_cam_end_range_m: float = 20.0
    lane_cam_end_sigma_m: float = 0.1
    lane_cam_end_sigma_rel: float = 0.03
    lane_cam_end_scale: float = 0.02
    #: The map matcher's own settings (MapMatchConfig fields), where they are not derived from the figures above:
    #: a bundle's ``localizer`` section (``edge-run --localizer``), or a noise file's ``[map_match]`` table.
    map_match: dict = field(default_factory=dict)

    def __post_init__(self):
        # Finite and physical: sigma_m = inf once made every pose NaN.
        for k, hi in (("sigma_m", 1000.0), ("bias_sigma_m", 1000.0), ("heading_sigma_deg", 180.0),
                      ("dropout_s", 3600.0), ("jump_m", 1000.0), ("jump_s", 3600.0), ("odo_speed_sigma", 10.0),
                      ("gyro_sigma_dps", 360.0), ("lane_cam_sigma_m", 10.0), ("lane_cam_heading_deg", 90.0),
                      ("lane_cam_end_range_m", 200.0), ("lane_cam_end_sigma_m", 10.0), ("lane_cam_end_sigma_rel", 1.0),
                      ("lane_cam_end_scale", 0.5)):
            if not 0 <= getattr(self, k) <= hi:
                raise ValueError(f"{k} must be in [0, {hi:g}], got {getattr(self, k)}")
        if not 0 < self.bias_tau_s <= 1e6:
            raise ValueError(f"bias_tau_s must be in (0, 1e6], got {self.bias_tau_s}")
        if not 0 < self.fix_hz <= 100:
            raise ValueError(f"fix_hz must be in (0, 100], got {self.fix_hz}")
        if not 0 < self.lane_cam_hz <= 100:
            raise ValueError(f"lane_cam_hz must be in (0, 100], got {self.lane_cam_hz}")
        for k in ("dropout_prob", "jump_prob", "lane_cam_miss_prob", "lane_cam_wrong_prob"):
            if not 0 <= getattr(self, k) < 1:
                raise ValueError(f"{k} must be in [0, 1), got {getattr(self, k)}")
        if self.between_fixes not in ("hold", "dead-reckon"):
            raise ValueError(f"between_fixes must be 'hold' or 'dead-reckon', got {self.between_fixes!r}")
        if self.localizer not in LOCALIZERS:
            raise ValueError(f"localizer must be one of {', '.join(LOCALIZERS)}, got {self.localizer!r}")
        if self.map_match:
            try:
                MapMatchConfig.from_dict(self.map_match, "map_match")
            except LocalizationError as e:  # a ValueError, so that msgspec names the field as for any other
                raise ValueError(str(e)) from None

    def __hash__(self) -> int:  # hashable as before map_match: a dict field would make it unhashable
        return hash(tuple((f, tuple(sorted(v.items())) if f == "map_match" else v)
                          for f, v in self.__dict__.items()))

    @property
    def is_truth(self) -> bool:
        """True when this model returns the true pose every step (the env then skips it entirely)."""
        errs = (self.sigma_m, self.bias_sigma_m, self.heading_sigma_deg, self.dropout_prob, self.jump_prob)
        return self.localizer == "raw" and not any(errs) and self.fix_hz >= 100

    @property
    def map_matched(self) -> bool:
        """True when the localizer matches to the town's lanes (and so needs its ``LaneMap``)."""
        return self.localizer.startswith("map-matched")

    def to_dict(self) -> dict:
        return asdict(self)


#: The named presets. σ is per axis (a 2.5 m CEP receiver has σ = 2.5 / 1.18 = 2.1 m).
LOCALIZATION_PRESETS: dict[str, LocalizationSpec] = {
    "none": LocalizationSpec(fix_hz=100.0),
    "rtk": LocalizationSpec(sigma_m=0.02, heading_sigma_deg=0.2, fix_hz=10.0),
    "dual-band": LocalizationSpec(sigma_m=0.5, bias_sigma_m=0.2, bias_tau_s=60.0, heading_sigma_deg=1.0, fix_hz=10.0),
    "consumer": LocalizationSpec(sigma_m=2.1, bias_sigma_m=1.0, bias_tau_s=30.0, heading_sigma_deg=3.0, fix_hz=5.0),
    "urban-canyon": LocalizationSpec(
        sigma_m=5.0, bias_sigma_m=2.0, bias_tau_s=30.0, heading_sigma_deg=8.0, fix_hz=5.0,
        dropout_prob=0.01, dropout_s=3.0, jump_prob=0.02, jump_m=15.0, jump_s=2.0,
    ),
}


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class GnssReceiver:
    """Fixes of the true pose under ``spec``'s error model, drawn from ``rng`` (one per episode)."""

    def __init__(self, spec: LocalizationSpec, rng: np.random.Generator):
        self.spec, self.rng = spec, rng
        s = spec
        self.period = 1.0 / s.fix_hz
        self.bias = rng.normal(0.0, s.bias_sigma_m, 2) if s.bias_sigma_m else np.zeros(2)
        self._next_t = 0.0
        self._last_t = 0.0
        self._outage_until = -math.inf
        self._jump_until = -math.inf
        self._jump = np.zeros(2)

    def due(self, t: float) -> bool:
        return t >= self._next_t - 1e-9

    def fix(self, t: float, x: float, y: float, yaw: float, *, force: bool = False):
        """The fix at ``t`` as (x, y, yaw), or None when it is lost in an outage. Call when ``due(t)``."""
        s, rng = self.spec, self.rng
        dt = t - self._last_t
        self._last_t = t
        self._next_t = t + self.period
        if s.bias_sigma_m and dt > 0:  # exact discretisation of the first-order Gauss–Markov process
            phi = math.exp(-dt / s.bias_tau_s)
            self.bias = phi * self.bias + s.bias_sigma_m * math.sqrt(1 - phi * phi) * rng.normal(size=2)
        if not force:
            if t < self._outage_until - 1e-9:
                return None
            if s.dropout_prob and rng.random() < s.dropout_prob:
                self._outage_until = t + s.dropout_s
                return None
        if t >= self._jump_until - 1e-9:
            self._jump = np.zeros(2)
            if s.jump_prob and rng.random() < s.jump_prob:
                a = rng.uniform(-math.pi, math.pi)
                self._jump = s.jump_m * np.array([math.cos(a), math.sin(a)])
                self._jump_until = t + s.jump_s
        err = self.bias + self._jump + (rng.normal(0.0, s.sigma_m, 2) if s.sigma_m else 0.0)
        hdg = yaw + (math.radians(s.heading_sigma_deg) * rng.normal() if s.heading_sigma_deg else 0.0)
        return float(x + err[0]), float(y + err[1]), _wrap(hdg)


def lane_map(net, name: str = "town") -> LaneMap:
    """The lanes and connectors of a ``RoadNetwork`` as the runtime's ``LaneMap`` (plain arrays); the lanes are
    marked (a camera reads them), the connectors through junctions are not."""
    pts = [s.points for s in net.segments]
    per = lambda f: np.concatenate([np.full(len(p) - 1, f(s)) for p, s in zip(pts, net.segments)])  # noqa: E731
    to_end = []  # a lane's markings end where it does (at the junction mouth); a connector has none
    for p, seg in zip(pts, net.segments):
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
        to_end.append(cum[-1] - cum[:-1] if seg.kind == "lane" else np.full(len(p) - 1, np.inf))
    return LaneMap(np.concatenate([p[:-1] for p in pts]), np.concatenate([p[1:] for p in pts]),
                   per(lambda s: s.lane_width), name, marked=per(lambda s: s.kind == "lane"),
                   to_end=np.concatenate(to_end))


class LaneCamera:
    """A forward camera's lane reading, ``lane_cam_hz`` times a second, as a shipping lane-keeping module reports
    it: the scooter's offset from the centre of the marked lane it rides in, its heading relative to that lane,
    and, within ``lane_cam_end_range_m``, how far ahead the lane's markings end (the junction mouth). It reads the
    lane as the map draws it (a real one reads the markings, the kerb or the stop line, whose places the map
    stores: the same information). No reading inside a junction (no markings), nor when the scooter is more than
    half a lane off its lane's centre or 30 degrees off its direction (the lines are out of view), nor on a
    missed frame; a wrong reading (the neighbour's line) is a lane width out. The range to the end carries the
    camera's pitch error as a scale error drawn once per episode (``lane_cam_end_scale``, 1 sigma), on top of
    white noise of ``lane_cam_end_sigma_m`` plus ``lane_cam_end_sigma_rel`` of the range."""

    def __init__(self, spec: LocalizationSpec, lanes: LaneMap, rng: np.random.Generator):
        self.spec, self.lanes, self.rng = spec, lanes, rng
        self.period = 1.0 / spec.lane_cam_hz
        self._next_t = -math.inf
        self.scale = 1.0 + spec.lane_cam_end_scale * rng.normal()

    def read(self, t: float, x: float, y: float, yaw: float) -> LaneReading | None:
        s, rng = self.spec, self.rng
        if t < self._next_t - 1e-9:
            return None
        self._next_t = t + self.period
        miss, wrong, e_off, e_hdg, e_end = rng.random(), rng.random(), *rng.normal(size=3)  # a fixed draw per frame
        i, offset, heading, end = self.lanes.locate(x, y, yaw)
        rel = _wrap(yaw - heading)
        w = float(self.lanes.width[i])
        out_of_view = abs(offset) > w / 2 or abs(rel) > math.radians(30.0)
        if not self.lanes.marked[i] or out_of_view or miss < s.lane_cam_miss_prob:
            return None
        if wrong < s.lane_cam_wrong_prob:
            offset += w if e_off > 0 else -w
        end_m = None
        if 0.5 <= end <= s.lane_cam_end_range_m:
            end_m = end * self.scale + (s.lane_cam_end_sigma_m + s.lane_cam_end_sigma_rel * end) * e_end
        return LaneReading(offset + s.lane_cam_sigma_m * e_off, rel + math.radians(s.lane_cam_heading_deg) * e_hdg,
                           end_m)


#: Particles of the map matcher with the lane camera: its readings keep the cloud tight, and 128 measured as
#: 256 do (20 held-out routes, 100 ms: 100 % success under consumer and urban-canyon, pose error 0.38 / 0.44 m
#: against 0.34 / 0.44; ``localization_lane_particles_128``) at about half the cost per step.
LANE_CAMERA_PARTICLES = 128


def map_match_config(spec: LocalizationSpec) -> MapMatchConfig:
    """The particle filter set to the receiver's, the odometry's and the lane camera's datasheet figures, unless
    ``spec.map_match`` holds its settings."""
    if spec.map_match:
        return MapMatchConfig.from_dict(spec.map_match, "map_match")
    camera = {"particles": LANE_CAMERA_PARTICLES} if spec.localizer == "map-matched+lane" else {}
    return MapMatchConfig(**camera, sigma_m=spec.sigma_m, bias_sigma_m=spec.bias_sigma_m, bias_tau_s=spec.bias_tau_s,
                          heading_sigma_deg=spec.heading_sigma_deg, jump_m=spec.jump_m, fix_hz=spec.fix_hz,
                          odo_speed_sigma=spec.odo_speed_sigma, gyro_sigma_dps=spec.gyro_sigma_dps,
                          camera_offset_sigma_m=max(spec.lane_cam_sigma_m, 0.01),
                          camera_heading_sigma_deg=max(spec.lane_cam_heading_deg, 0.1),
                          camera_outlier_prob=min(max(spec.lane_cam_wrong_prob, 0.01), 0.5),
                          camera_end_sigma_m=max(spec.lane_cam_end_sigma_m, 0.01),
                          # the per-episode scale error, as a share of the range (the filter cannot tell it apart)
                          camera_end_sigma_rel=math.hypot(spec.lane_cam_end_sigma_rel, spec.lane_cam_end_scale),
                          camera_end_span_m=spec.lane_cam_end_range_m)


class Localizer:
    """The pose estimate a scooter would have: call ``reset`` with the start pose, then ``update`` once per
    control step with the true state (and the odometry it implies); both return (x, y, yaw) estimated.
    ``lanes`` (the town's ``LaneMap``) is what the ``map-matched`` localizer matches to."""

    def __init__(self, spec: LocalizationSpec, lanes: LaneMap | None = None):
        self.spec = spec
        self.pose = (0.0, 0.0, 0.0)
        self.matcher = None
        self.lanes = lanes
        self.camera: LaneCamera | None = None
        if spec.map_matched:
            if lanes is None:
                raise ValueError("the map-matched localizer needs the town's lanes")
            self.matcher = MapMatcher(lanes, map_match_config(spec))

    def reset(self, rng: np.random.Generator, t: float, x: float, y: float, yaw: float) -> tuple[float, float, float]:
        s = self.spec
        self.rng = rng
        self.gnss = GnssReceiver(s, rng)
        self._t = t
        # The first fix always arrives: a scooter does not start its ride before the receiver has one.
        fx = self.gnss.fix(t, x, y, yaw, force=True)
        self.pose = fx
        self.fixes = 1
        if s.localizer == "fused":
            pos_var = s.sigma_m**2 + s.bias_sigma_m**2 + 1e-4
            self.P = np.diag([pos_var, pos_var, math.radians(s.heading_sigma_deg) ** 2 + 1e-6])
        elif self.matcher is not None:
            # its own stream, spawned from the episode's: the fixes stay those every other localizer sees
            pf_seq, cam_seq = rng.bit_generator.seed_seq.spawn(2)
            self.pose = self.matcher.reset(np.random.default_rng(pf_seq), fx)
            if s.localizer == "map-matched+lane":
                self.camera = LaneCamera(s, self.lanes, np.random.default_rng(cam_seq))
        return self.pose

    def odometry(self, speed: float, yaw_rate: float) -> tuple[float, float]:
        """What the wheel encoder and the gyro read for the true ``speed`` and ``yaw_rate``."""
        s, rng = self.spec, self.rng
        v = speed * (1 + s.odo_speed_sigma * rng.normal()) if s.odo_speed_sigma else speed
        w = yaw_rate + (math.radians(s.gyro_sigma_dps) * rng.normal() if s.gyro_sigma_dps else 0.0)
        return v, w

    def update(self, t: float, x: float, y: float, yaw: float, speed: float, yaw_rate: float):
        s = self.spec
        dt = t - self._t
        self._t = t
        v, w = self.odometry(speed, yaw_rate)
        fx = self.gnss.fix(t, x, y, yaw) if self.gnss.due(t) else None
        if fx is not None:
            self.fixes += 1
        if self.matcher is not None:
            lane = self.camera.read(t, x, y, yaw) if self.camera is not None else None
            self.pose = self.matcher.update(v, w, dt, fx, lane)
        elif s.localizer == "fused":
            self._predict(v, w, dt)
            if fx is not None:
                self._correct(fx)
        elif fx is not None:
            self.pose = fx
        elif s.between_fixes == "dead-reckon":
            px, py, pyaw = self.pose
            mid = pyaw + 0.5 * w * dt
            self.pose = (px + v * dt * math.cos(mid), py + v * dt * math.sin(mid), _wrap(pyaw + w * dt))
        return self.pose

    # ---- the EKF (state x, y, yaw; odometry is the input, a fix the measurement) ----------------------
    def _predict(self, v: float, w: float, dt: float) -> None:
        s = self.spec
        px, py, pyaw = self.pose
        mid = pyaw + 0.5 * w * dt
        c, si = math.cos(mid), math.sin(mid)
        self.pose = (px + v * dt * c, py + v * dt * si, _wrap(pyaw + w * dt))
        F = np.array([[1.0, 0.0, -v * dt * si], [0.0, 1.0, v * dt * c], [0.0, 0.0, 1.0]])
        sv = max(s.odo_speed_sigma * abs(v), 0.01)
        sw = max(math.radians(s.gyro_sigma_dps), 1e-3)
        G = np.array([[dt * c, 0.0], [dt * si, 0.0], [0.0, dt]])
        # The bias is not in the state: a little extra position noise keeps the filter from trusting
        # its own prediction so much that it cannot follow the bias as it wanders.
        q_bias = (s.bias_sigma_m**2) * 2 * dt / s.bias_tau_s + (_SLIP_MPS * dt) ** 2
        self.P = F @ self.P @ F.T + G @ np.diag([sv * sv, sw * sw]) @ G.T + np.diag([q_bias, q_bias, 0.0])

    def _correct(self, fx: tuple[float, float, float]) -> None:
        s = self.spec
        r_pos = max(s.sigma_m**2, 1e-4)
        r_hdg = max(math.radians(s.heading_sigma_deg) ** 2, 1e-6)
        z = np.array([fx[0] - self.pose[0], fx[1] - self.pose[1], _wrap(fx[2] - self.pose[2])])
        S = self.P + np.diag([r_pos, r_pos, r_hdg])
        if float(z[:2] @ np.linalg.solve(S[:2, :2], z[:2])) > _GATE_CHI2:
            return  # a multipath jump: trust the odometry
        K = self.P @ np.linalg.inv(S)
        dx = K @ z
        self.pose = (self.pose[0] + dx[0], self.pose[1] + dx[1], _wrap(self.pose[2] + dx[2]))
        self.P = (np.eye(3) - K) @ self.P


def with_localizer(spec: LocalizationSpec, localizer: str | None) -> LocalizationSpec:
    """``spec`` with its localizer replaced (``None`` keeps it)."""
    return spec if localizer is None else replace(spec, localizer=localizer)
