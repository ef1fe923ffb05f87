"""Map-matched localization: a particle filter that keeps the scooter's pose on the lanes of its map.

A deployed scooter reads GNSS fixes (a few Hz, metres of error, a slowly wandering bias, now and then a
multipath jump or an outage), its wheel speed and its gyro; it also carries the map of lanes it rides on.
``MapMatcher`` fuses all four (and a lane camera's readings, where the scooter has one): a particle filter over the
position, moved by odometry and weighted by the fixes; every particle carries a Kalman estimate of the receiver's
bias (GNSS/INS loose coupling: the bias is a state, not noise); the heading has its own Kalman filter
(gyro-predicted, corrected by the fixes' heading); and the lane map places the ride's start on a lane.

Why the bias is a state: a consumer receiver's error is mostly a bias that wanders over tens of seconds (1 m
per axis, 30 s). A filter that treats it as white noise follows it: measured in closed loop (the expert's rule
on the observed image, consumer GNSS, 20 held-out routes), the EKF's across-track error correlates at 0.81 with
the bias across (this filter: 0.67 without the bias state, 0.51 with it), and the scooter, which steers by the
estimate, rides that far off its lane (with such a filter 2.3 m on one route, where a stop sign then never
counts as served and the ride times out). With the bias estimated, odometry carries the position and the
fixes correct it only as fast as the bias allows. Each particle's bias is a Kalman mean, all
sharing one variance (the bias is linear-Gaussian given the position: Rao-Blackwellised); a sampled bias per
particle (tried first) did worse: resampling then freezes the positions and the sampled biases absorb the fixes.

Why the lane counts at the start and not during the ride: the scooter steers by this estimate, so wherever the
estimate is wrong the scooter really is off the lane centre by that much, and a lane term ("the rider is near a
centreline") then agrees with the wrong estimate and holds it there. Measured on the same 20 routes at 100 ms
latency: success 70 % with a lane term every second, 80 % with one every 30 s, 85 % without; the drawn path
off the lane in 49.5 / 27.5 / 6.3 % of steps. At the start the scooter really is on a lane, so ``reset``
weights the cloud by its distance to the nearest lane centre: that pins the cross-track error, which odometry
then keeps. What no sensor here observes is the along-track error (the bias along the
road): it becomes a cross-track error after the next turn. ``lane_tau_s`` turns a lane term during the ride on
(for a rider who keeps to the lane whatever the estimate says).

Why a particle filter rather than an HMM over discrete lane positions: odometry moves a particle
continuously, so along-track distance stays exact between fixes, the lane term is one likelihood among
others (a mixture, so a real swerve off the lane is not a zero), and a junction's several lanes are
several clouds until the turn tells them apart. An HMM needs the position discretised finer than the
0.1 m the path image resolves, and transition tables per lane piece; 256 particles do it in a few numpy
operations per step. Why the heading is not a particle state: weighting particles by their distance to
the lane also selects those pointing back at the centre, which biases the heading (measured: 0.7 degrees
for tens of seconds); a heading so biased draws the path askew, the scooter follows it off the lane, and
the filter never sees it. The lane says where the scooter is, not where it points.

The lane camera (``update(..., lane=LaneReading(...))``, the simulator's ``map-matched+lane``): what the fixes,
the odometry and the map cannot observe, a forward camera can. A shipping lane-keeping module reports the
scooter's offset from the centre of the marked lane it rides in, its heading to that lane and, near a junction,
how far ahead the lane's markings end. Each particle's own offset from its lane and its own distance to that
lane's end are weighed against the reading (a mixture with the camera's wrong readings), and the heading's
filter takes the lane's direction plus the angle read. The offset pins the cross-track error however the estimate
steered the scooter, and so, after each turn, what was along-track error before it; the end of the markings pins
the along-track error before each junction. Two particle-filter mechanisms make the second work: a kernel jitter
along the road after each resampling (``_roughen``), and sensor resetting along the lane when three readings in
a row find no particle near where the markings end (``_reset_along``).

Robustness: a fix whose Mahalanobis distance from the cloud's predicted fix exceeds the chi-square gate
is a jump and is ignored (after ``relocalize_s`` of consecutive rejections the filter concludes it is the
one that is lost and restarts from the fixes); during an outage odometry carries the cloud. Everything
random comes from the generator handed to ``reset``, so an episode's estimate depends on its seed only.

The map is plain arrays (``LaneMap``: the start and end of every straight piece of every lane centreline,
and its lane's width), as a scooter would load it from a file; ``MapMatcher`` refuses, in one line, a fix
far from every lane of it rather than snapping that fix onto some lane (a map of another town).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from .errors import EdgeBCError

#: 2 degrees of freedom, p = 0.999: a fix further than this (Mahalanobis distance^2) from the cloud is a jump.
GATE_CHI2 = 13.8
#: The same for the heading of a fix (1 degree of freedom).
GATE_CHI2_1 = 10.8
#: Headings are bucketed in this many sectors; a lane piece belongs to every sector within this angle of its
#: direction, so a particle is matched to lanes within about 40-80 degrees of its heading: never the lane of
#: the other direction (180 degrees), always any lane a junction lets it turn into.
_HEADING_BINS = 8
_BIN_REACH = math.radians(60.0)
#: The map matchers: without and with the lane camera's readings (``MapMatcher.update(..., lane=...)``).
MAP_MATCHED_METHODS = ("map-matched", "map-matched+lane")
#: MapMatchConfig fields where infinity means "off": written None in a JSON manifest, which has no infinity.
_INF_FIELDS = ("lane_tau_s",)


class LocalizationError(EdgeBCError):
    """The localizer cannot place the scooter on its map (a fix far from every lane: the wrong map)."""


@dataclass(frozen=True)
class LaneMap:
    """Lane centrelines as straight pieces: ``starts`` and ``ends`` (M x 2, metres, in the direction of travel)
    and each piece's lane ``width`` (M,). ``name`` says where the map came from, for error messages."""

    starts: np.ndarray
    ends: np.ndarray
    width: np.ndarray
    name: str = "lane map"
    #: Which pieces have markings a camera reads (M bools; None: all): lanes do, paths through a junction do not.
    marked: np.ndarray | None = None
    #: Per piece, how far along its lane from the piece's start the lane's markings end (the junction mouth, m;
    #: None or inf: not known): what a lane camera's reading of "where the lines end" is matched against.
    to_end: np.ndarray | None = None

    def __post_init__(self):
        a, b, w = (np.asarray(v, dtype=float) for v in (self.starts, self.ends, self.width))
        if a.ndim != 2 or a.shape[1] != 2 or a.shape != b.shape or w.shape != (len(a),) or not len(a):
            raise LocalizationError(f"{self.name}: starts and ends must be M x 2 and width M (M > 0), got "
                                    f"{a.shape}, {b.shape}, {w.shape}")
        if not (np.isfinite(a).all() and np.isfinite(b).all() and (w > 0).all()):
            raise LocalizationError(f"{self.name}: lane pieces must be finite with a positive width")
        m = np.ones(len(a), dtype=bool) if self.marked is None else np.asarray(self.marked, dtype=bool)
        if m.shape != (len(a),) or not m.any():
            raise LocalizationError(f"{self.name}: marked must be M bools with at least one true, got {m.shape}")
        object.__setattr__(self, "starts", a)
        object.__setattr__(self, "ends", b)
        object.__setattr__(self, "width", w)
        e = np.full(len(a), np.inf) if self.to_end is None else np.asarray(self.to_end, dtype=float)
        if e.shape != (len(a),) or np.isnan(e).any():
            raise LocalizationError(f"{self.name}: to_end must be M numbers (inf: unknown), got {e.shape}")
        object.__setattr__(self, "marked", m)
        object.__setattr__(self, "to_end", e)
        # what every locate() needs, once: a lane camera reads at 10 Hz, and these cost half of a call on a town
        ab = b - a
        object.__setattr__(self, "_ab", ab)
        object.__setattr__(self, "_L2", np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12))
        object.__setattr__(self, "_heading", np.arctan2(ab[:, 1], ab[:, 0]))

    def subset(self, keep: np.ndarray) -> "LaneMap":
        """The map of the pieces ``keep`` selects."""
        return LaneMap(self.starts[keep], self.ends[keep], self.width[keep], self.name, self.marked[keep],
                       self.to_end[keep])

    def distance(self, x: float, y: float) -> float:
        """Distance from (x, y) to the nearest lane centreline of the map, whatever its direction."""
        return float(_segment_distance(np.array([x]), np.array([y]), self.starts, self.ends).min())

    def locate(self, x: float, y: float, yaw: float) -> tuple[int, float, float, float]:
        """The piece a rider at (x, y) heading ``yaw`` is on: the nearest one pointing within 60 degrees of the
        heading, its signed offset from the centreline (m, + to the left of the direction of travel), its
        direction (rad) and how far ahead along it the lane's markings end (m; inf: not known). What a lane
        camera reads, on the map's own geometry (the simulator's sensor model)."""
        a, ab, heading = self.starts, self._ab, self._heading
        d = _segment_distance(np.array([x]), np.array([y]), a, self.ends, ab, self._L2)[0]
        d[np.abs(_wrap(heading - yaw)) > _BIN_REACH] = np.inf
        i = int(np.argmin(d))
        n = max(float(np.hypot(*ab[i])), 1e-9)
        offset = (ab[i, 0] * (y - a[i, 1]) - ab[i, 1] * (x - a[i, 0])) / n
        along = (ab[i, 0] * (x - a[i, 0]) + ab[i, 1] * (y - a[i, 1])) / n
        return i, float(offset), float(heading[i]), float(self.to_end[i] - along)


@dataclass(frozen=True)
class LaneReading:
    """What a lane camera reports in one frame: the scooter's offset from the centre of the marked lane it rides
    in (m, + left of the lane's direction), its heading relative to the lane (rad, + left), and, when the end of
    the lane's markings (the junction mouth, a stop line) is in view, how far ahead that is (m)."""

    offset_m: float
    heading_rad: float
    end_m: float | None = None


@dataclass(frozen=True)
class MapMatchConfig:
    """The sensors' datasheet figures the filter assumes (SI units, angles in degrees) and its own settings."""

    sigma_m: float = 2.1  # white noise of a fix, per axis
    bias_sigma_m: float = 1.0  # the fix's Gauss-Markov bias, per axis
    bias_tau_s: float = 30.0
    heading_sigma_deg: float = 3.0
    jump_m: float = 0.0  # the receiver's worst multipath jump (only widens the refusal distance)
    odo_speed_sigma: float = 0.02  # relative
    gyro_sigma_dps: float = 0.3
    #: How far from the lane centre a rider is (1 sigma), and the share of the time it is off every lane: the
    #: lane term is this mixture, so a scooter really off its lane (a swerve, or an offset its own estimate
    #: caused) costs a bounded amount, not a zero.
    lane_sigma_m: float = 0.5
    off_lane_prob: float = 0.1
    #: The ride starts in a lane: ``reset`` weights the cloud by a Gaussian of this sigma about the nearest lane
    #: centre (no off-lane share). 0.15 m measured 80 % success against 85 % at 0.3 m (20 routes, consumer).
    start_lane_sigma_m: float = 0.3
    #: The lane term during the ride counts as one observation per this many seconds (inf: none). Off by
    #: default: in closed loop it holds a wrong estimate (module docstring: 70 % success at 1 s, 80 % at 30 s,
    #: 85 % off, 20 routes under consumer GNSS). Where it is on it is slowed further where the receiver is poor,
    #: so that the fixes can still pull a whole-lane offset over.
    lane_tau_s: float = math.inf
    fix_hz: float = 5.0  # how often fixes come: with sigma_m, how fast they can pull the estimate across a lane
    #: Wheel slip and lean the odometry model ignores, as a position random walk: how far the fixes may move the
    #: position rather than the bias (0.05 and 0.3 m/s measured 85 % success, as 0.15 does: 20 routes, consumer).
    slip_mps: float = 0.15
    #: The lane camera (``update(..., lane=...)``): its offset from the lane centre and heading to the lane, 1
    #: sigma, and the share of its readings that are wrong (a neighbour's line, a kerb taken for a marking): the
    #: reading counts as this mixture with a uniform over ``camera_outlier_span_m``, so a wrong one costs little.
    camera_offset_sigma_m: float = 0.15
    camera_heading_sigma_deg: float = 1.5
    camera_outlier_prob: float = 0.05
    camera_outlier_span_m: float = 8.0
    #: The range to the end of the markings, 1 sigma: this plus this share of the range.
    camera_end_sigma_m: float = 0.1
    camera_end_sigma_rel: float = 0.03
    camera_end_span_m: float = 20.0  # the wrong readings' spread, as for the offset
    #: This many readings of the end in a row, none within 3 sigma of any particle: the cloud is lost along the
    #: road, and part of it is moved to where the reading says (``_reset_along``).
    camera_reset_after: int = 3
    particles: int = 256
    #: Estimate the fix's bias (a Kalman filter per particle). Off, the bias is white noise of the fix.
    bias_state: bool = True
    #: Jitter the positions along the road after each resampling (a regularised particle filter; ``_roughen``).
    roughen: bool = True
    relocalize_s: float = 5.0  # consecutive rejected fixes this long: the filter is lost, restart from fixes
    #: A fix further than max(this, 4 sigma of the fix + jump_m) from every lane is refused: the wrong map.
    refuse_m: float = 10.0
    cell_m: float = 0.5  # the lane lookup grid's resolution

    def __post_init__(self):
        for k in ("sigma_m", "bias_sigma_m", "heading_sigma_deg", "jump_m", "odo_speed_sigma", "gyro_sigma_dps",
                  "slip_mps", "camera_end_sigma_rel"):
            if not getattr(self, k) >= 0:
                raise LocalizationError(f"map matching: {k} must be >= 0, got {getattr(self, k)}")
        for k in ("bias_tau_s", "lane_sigma_m", "start_lane_sigma_m", "lane_tau_s", "fix_hz", "relocalize_s",
                  "refuse_m", "cell_m", "camera_offset_sigma_m", "camera_heading_sigma_deg", "camera_outlier_span_m",
                  "camera_end_sigma_m", "camera_end_span_m"):
            if not getattr(self, k) > 0:
                raise LocalizationError(f"map matching: {k} must be > 0, got {getattr(self, k)}")
        for k in ("off_lane_prob", "camera_outlier_prob"):
            if not 0 < getattr(self, k) < 1:
                raise LocalizationError(f"map matching: {k} must be in (0, 1), got {getattr(self, k)}")
        if not self.camera_reset_after >= 1:
            raise LocalizationError(f"map matching: camera_reset_after must be >= 1, got {self.camera_reset_after}")
        if not 16 <= self.particles <= 100_000:
            raise LocalizationError(f"map matching: particles must be in 16..100000, got {self.particles}")

    @property
    def fix_sigma_m(self) -> float:
        """The total error of one fix (white noise and bias), per axis."""
        return math.hypot(max(self.sigma_m, 0.02), self.bias_sigma_m)

    def to_dict(self) -> dict:
        """Every field, JSON-safe: an infinite ``lane_tau_s`` (no lane term during the ride) is written None."""
        return {f.name: (None if isinstance(v := getattr(self, f.name), float) and math.isinf(v) else v)
                for f in fields(self)}

    @classmethod
    def from_dict(cls, d, where: str = "map matching") -> "MapMatchConfig":
        """The config a ``to_dict`` (a bundle manifest's ``localizer.config``, a noise file's ``map_match``) holds;
        a field left out keeps its default. Unknown fields, wrong types and values out of range are one-line
        LocalizationErrors naming ``where``."""
        if not isinstance(d, dict):
            raise LocalizationError(f"{where}: must be a table of MapMatchConfig fields, got {type(d).__name__}")
        kinds = {f.name: f.type for f in fields(cls)}
        if unknown := sorted(set(d) - set(kinds), key=str):
            raise LocalizationError(f"{where}: unknown field {str(unknown[0])!r} (MapMatchConfig has "
                                    f"{', '.join(kinds)})")
        want = {"bool": "true or false", "int": "an integer", "float": "a finite number"}
        out = {}
        for k, v in d.items():
            kind = kinds[k]
            if kind == "bool":
                ok = isinstance(v, bool)
            elif kind == "int":
                ok = isinstance(v, int) and not isinstance(v, bool)
            else:  # an integer is a float here; infinity (None in JSON) only where it means "off"
                if v is None and k in _INF_FIELDS:
                    v = math.inf
                ok = isinstance(v, (int, float)) and not isinstance(v, bool) and (
                    math.isfinite(v) or (k in _INF_FIELDS and v == math.inf))
            if not ok:
                raise LocalizationError(f"{where}: {k} must be {want[kind]}, got {v!r}")
            out[k] = float(v) if kind == "float" else v
        try:
            return cls(**out)
        except LocalizationError as e:
            raise LocalizationError(f"{where}: {str(e).removeprefix('map matching: ')}") from None


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _segment_distance(px: np.ndarray, py: np.ndarray, a: np.ndarray, b: np.ndarray, ab=None, L2=None) -> np.ndarray:
    """Distances (len(px) x len(a)) from points to segments a->b (``ab`` and ``L2``: b - a and its squared
    length, where the caller keeps them)."""
    if ab is None:
        ab = b - a
        L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    dx, dy = px[:, None] - a[None, :, 0], py[:, None] - a[None, :, 1]
    t = np.clip((dx * ab[:, 0] + dy * ab[:, 1]) / L2, 0.0, 1.0)
    return np.hypot(dx - t * ab[:, 0], dy - t * ab[:, 1])


class _LaneGrid:
    """For every cell of a grid over the map and every heading sector, the lane piece nearest the cell centre
    among those pointing that way (-1: none within ``reach``): a lookup, so a step costs O(particles)."""

    def __init__(self, lanes: LaneMap, cell: float, reach: float):
        a, b = lanes.starts, lanes.ends
        lo = np.minimum(a, b).min(axis=0) - reach
        hi = np.maximum(a, b).max(axis=0) + reach
        self.origin, self.cell = lo, cell
        self.shape = tuple(int(v) + 1 for v in np.ceil((hi - lo) / cell))  # (nx, ny)
        nx_, ny_ = self.shape
        heading = np.arctan2(b[:, 1] - a[:, 1], b[:, 0] - a[:, 0])
        centres = -np.pi + (np.arange(_HEADING_BINS)) * (2 * np.pi / _HEADING_BINS)
        best = np.full((_HEADING_BINS, ny_, nx_), np.inf, dtype=np.float32)
        self.piece = np.full((_HEADING_BINS, ny_, nx_), -1, dtype=np.int32)
        for i in range(len(a)):
            bins = np.flatnonzero(np.abs(_wrap(centres - heading[i])) <= _BIN_REACH)
            (x0, y0), (x1, y1) = np.floor((np.minimum(a[i], b[i]) - reach - lo) / cell).astype(int), \
                np.ceil((np.maximum(a[i], b[i]) + reach - lo) / cell).astype(int)
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, nx_ - 1), min(y1, ny_ - 1)
            gx = lo[0] + (np.arange(x0, x1 + 1) + 0.5) * cell
            gy = lo[1] + (np.arange(y0, y1 + 1) + 0.5) * cell
            X, Y = np.meshgrid(gx, gy)
            d = _segment_distance(X.ravel(), Y.ravel(), a[i:i + 1], b[i:i + 1]).reshape(X.shape).astype(np.float32)
            d[d > reach] = np.inf
            for k in bins:
                view = best[k, y0:y1 + 1, x0:x1 + 1]
                closer = d < view
                view[closer] = d[closer]
                self.piece[k, y0:y1 + 1, x0:x1 + 1][closer] = i
        # Piece -1 is a sentinel far away: a particle outside every lane's reach gets no lane.
        self.a = np.vstack([a, [[1e9, 1e9]]])
        self.ab = np.vstack([b - a, [[1.0, 0.0]]])
        self.L2 = np.einsum("ij,ij->i", self.ab, self.ab)
        # per piece (and the sentinel): start, unit direction and the distance to its lane's end, finite so that no
        # particle's reading is NaN
        self.frame = np.column_stack([self.a, self.ab / np.sqrt(self.L2)[:, None],
                                      np.append(np.minimum(lanes.to_end, 1e9), 1e9)])
        self._scale = 1.0 / cell
        self._bin_scale = _HEADING_BINS / (2 * np.pi)

    def match(self, x: np.ndarray, y: np.ndarray, yaw) -> np.ndarray:
        """The lane piece each particle is matched to (-1 where none, which indexes the far-away sentinel);
        ``yaw`` (one heading or one per particle) need not be wrapped."""
        mn, mx = np.minimum, np.maximum  # two ufuncs: a third of np.clip's cost on a few hundred values
        ix = ((x - self.origin[0]) * self._scale).astype(np.intp)
        iy = ((y - self.origin[1]) * self._scale).astype(np.intp)
        mn(mx(ix, 0, out=ix), self.shape[0] - 1, out=ix)
        mn(mx(iy, 0, out=iy), self.shape[1] - 1, out=iy)
        if np.ndim(yaw) == 0:  # the filter's one heading: one sector's plane, indexed flat
            k = int(round((float(yaw) + math.pi) * self._bin_scale)) % _HEADING_BINS
            iy *= self.shape[0]
            iy += ix
            return self.piece[k].take(iy)
        k = np.rint((np.asarray(yaw) + np.pi) * self._bin_scale).astype(np.intp) % _HEADING_BINS
        return self.piece[k, iy, ix]

    def distance(self, x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """Distance of each particle to the lane it is matched to (1e9 where none); ``yaw`` need not be wrapped."""
        mn, mx = np.minimum, np.maximum
        p = self.match(x, y, yaw)
        a, ab = self.a[p], self.ab[p]
        dx, dy = x - a[:, 0], y - a[:, 1]
        t = mn(mx((dx * ab[:, 0] + dy * ab[:, 1]) / self.L2[p], 0.0), 1.0)
        return np.hypot(dx - t * ab[:, 0], dy - t * ab[:, 1])

    def offset(self, x: np.ndarray, y: np.ndarray, yaw) -> tuple[np.ndarray, np.ndarray]:
        """Each particle's signed offset from the centreline of its matched piece (+ left of its direction), how
        far ahead along it its lane's markings end, and the piece (where none is in reach, the sentinel's -1 and
        readings of about 1e9 m, which no reading matches)."""
        p = self.match(x, y, yaw)
        ax, ay, ux, uy, to_end = self.frame[p].T  # one gather: the piece's start, unit direction, end of markings
        dx, dy = x - ax, y - ay
        return ux * dy - uy * dx, to_end - (ux * dx + uy * dy), p


class MapMatcher:
    """The particle filter. ``reset`` with the first fix, then once per control step ``update`` with the
    odometry (speed m/s, yaw rate rad/s, dt s) and the fix of this step (x, y, heading) or None."""

    def __init__(self, lanes: LaneMap, config: MapMatchConfig = MapMatchConfig()):
        self.lanes, self.cfg = lanes, config
        c = config
        self.grid_reach = reach = max(4.0 * c.lane_sigma_m, float(lanes.width.max()))
        self.grid = _LaneGrid(lanes, c.cell_m, reach)
        self._cam_grid: _LaneGrid | None = None
        self.refuse_m = max(c.refuse_m, 4.0 * c.fix_sigma_m + c.jump_m)
        # A scooter a whole lane off its estimate must be pulled over by the fixes, whose evidence for an offset W
        # grows at fix_hz * W^2 / (2 sigma^2) a second: the lane term, bounded at log(1/off_lane_prob) per
        # lane_tau_s, is slowed to half that rate where the receiver is poor (urban-canyon: one look per 4.4 s).
        w = float(np.median(lanes.width))
        fix_rate = c.fix_hz * w * w / (2.0 * c.fix_sigma_m ** 2)
        self.lane_tau_s = max(c.lane_tau_s, 2.0 * math.log(1.0 / c.off_lane_prob) / fix_rate)
        self._log_off = math.log(c.off_lane_prob)
        self._log_on = math.log(1.0 - c.off_lane_prob)
        self.pose = (0.0, 0.0, 0.0)
        self.rejected = 0  # fixes thrown away as jumps, this episode
        self.lane_readings = 0  # lane-camera readings used, this episode
        self.along_resets = 0

    # ---- the filter ---------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator, fix: tuple[float, float, float]) -> tuple[float, float, float]:
        """Start a ride at the first fix (x, y, heading); refuses one far from every lane of the map."""
        self.rng = rng
        self._check_on_map(fix)
        self._spawn(fix)
        self.rejected = 0
        self.lane_readings = 0
        self.along_resets = 0  # sensor resettings along the lane from the camera, this episode
        self._end_misses = 0
        self._clock = 0.0
        self._rejecting_since: float | None = None  # the clock at the first of the rejected fixes in a row
        # the ride starts in a lane: pin the cloud to it (the cross-track error odometry then keeps)
        d = self._lane_distance() / self.cfg.start_lane_sigma_m
        self.logw -= 0.5 * d * d
        self._resample()
        self.pose = self._estimate()
        return self.pose

    def update(self, speed: float, yaw_rate: float, dt: float, fix: tuple[float, float, float] | None,
               lane: LaneReading | None = None):
        """One control step: the odometry, the fix of this step (or None) and the lane camera's reading of this
        step (or None)."""
        c, n = self.cfg, self.cfg.particles
        self._clock += dt
        if dt > 0:
            e = self.rng.standard_normal((4, n))  # one draw for every noise of the step
            v = speed * (1.0 + c.odo_speed_sigma * e[0])
            mid = self.heading + 0.5 * yaw_rate * dt + math.sqrt(self.heading_var) * e[1]
            self.heading += yaw_rate * dt  # unwrapped: every use is periodic
            self.heading_var += (self._gyro_sigma * dt) ** 2
            slip = c.slip_mps * dt
            self.x += v * dt * np.cos(mid) + slip * e[2]
            self.y += v * dt * np.sin(mid) + slip * e[3]
            if c.bias_state:  # the Gauss-Markov bias, exactly discretised: every particle's mean, the shared variance
                phi = math.exp(-dt / c.bias_tau_s)
                self.bx *= phi
                self.by *= phi
                self.bias_var = phi * phi * self.bias_var + c.bias_sigma_m ** 2 * (1.0 - phi * phi)
            if math.isfinite(self.lane_tau_s):
                self._lane_weight(min(dt / self.lane_tau_s, 1.0))
        if fix is not None:
            self._correct(fix)
        if lane is not None:
            self._correct_lane(lane)
        self._resample()
        self.pose = self._estimate()
        return self.pose

    def _spawn(self, fix) -> None:
        c, n, rng = self.cfg, self.cfg.particles, self.rng
        self._gyro_sigma = math.radians(max(c.gyro_sigma_dps, 0.01))
        self.x = fix[0] + c.fix_sigma_m * rng.standard_normal(n)
        self.y = fix[1] + c.fix_sigma_m * rng.standard_normal(n)
        # each particle's bias: the Kalman posterior given this fix and that particle's position
        b2 = c.bias_sigma_m ** 2 if c.bias_state else 0.0
        k = b2 / (b2 + self._white_var)
        self.bx, self.by = k * (fix[0] - self.x), k * (fix[1] - self.y)
        self.bias_var = (1.0 - k) * b2
        self.heading, self.heading_var = float(fix[2]), math.radians(max(c.heading_sigma_deg, 0.1)) ** 2
        self.logw = np.zeros(n)

    @property
    def _white_var(self) -> float:
        """The variance of a fix that is not the estimated bias (per axis)."""
        c = self.cfg
        return max(c.sigma_m, 0.02) ** 2 if c.bias_state else c.fix_sigma_m ** 2

    def _lane_distance(self) -> np.ndarray:
        return self.grid.distance(self.x, self.y, np.full(len(self.x), self.heading))

    def _lane_weight(self, weight: float) -> None:
        """The lane term, as ``weight`` observations: the mixture's log-likelihood tempered by it."""
        d = self._lane_distance() / self.cfg.lane_sigma_m
        self.logw += weight * np.logaddexp(self._log_on - 0.5 * d * d, self._log_off)

    def _correct(self, fix) -> None:
        c = self.cfg
        if c.heading_sigma_deg:  # the heading's own Kalman filter: gyro-predicted, corrected by the fix's heading
            self._correct_heading(fix[2], math.radians(c.heading_sigma_deg) ** 2)
        w = self._weights()
        px, py = self.x + self.bx, self.y + self.by  # the fix each particle predicts
        mx, my = float(w @ px), float(w @ py)
        ex, ey = px - mx, py - my
        r = self._white_var + self.bias_var  # a particle's fix: its position, its bias mean, this variance
        sxx, syy, sxy = float(w @ (ex * ex)) + r, float(w @ (ey * ey)) + r, float(w @ (ex * ey))
        zx, zy = fix[0] - mx, fix[1] - my
        d2 = (zx * zx * syy - 2 * zx * zy * sxy + zy * zy * sxx) / (sxx * syy - sxy * sxy)
        if d2 > GATE_CHI2:
            self.rejected += 1
            if self._rejecting_since is None:
                self._rejecting_since = self._clock
            elif self._clock - self._rejecting_since >= c.relocalize_s:
                # every fix has disagreed for seconds: it is the filter that is lost, not the receiver; mid-ride
                # the scooter is not known to be on a centreline, so the lane counts as the mixture, once
                self._check_on_map(fix)
                self._spawn(fix)
                self._lane_weight(1.0)
                self._rejecting_since = None
            return
        self._rejecting_since = None
        fx, fy = fix[0] - px, fix[1] - py
        self.logw -= (0.5 / r) * (fx * fx + fy * fy)
        k = self.bias_var / r  # each particle's bias Kalman update (0 without a bias state)
        self.bx += k * fx
        self.by += k * fy
        self.bias_var *= 1.0 - k

    @property
    def _camera_grid(self) -> _LaneGrid:
        """The lookup over the marked pieces only (what a lane camera can read), built on the first reading."""
        if self._cam_grid is None:
            L = self.lanes
            self._cam_grid = self.grid if L.marked.all() else _LaneGrid(L.subset(L.marked), self.cfg.cell_m,
                                                                          self.grid_reach)
        return self._cam_grid

    def _correct_lane(self, lane: LaneReading) -> None:
        """The lane camera's reading: the heading against the lane's direction (the heading's Kalman filter) and
        each particle weighted by how well its own offset from its lane (and, when read, its distance to the end
        of the lane's markings) matches the reading, each a mixture with the camera's wrong readings, so one of
        those costs a bounded amount. It observes what the fixes and the odometry cannot: where across its lane
        the scooter really is, wherever its estimate has put it, and, near a junction, where along it."""
        c, g = self.cfg, self._camera_grid
        z_off, z_rel = float(lane.offset_m), float(lane.heading_rad)
        off, end, piece = g.offset(self.x, self.y, self.heading)
        p = int(piece[int(np.argmax(self.logw))])  # the lane of the likeliest particle
        if p >= 0:  # the lane's direction plus the angle read
            lane_dir = math.atan2(g.ab[p, 1], g.ab[p, 0])
            self._correct_heading(lane_dir + z_rel, math.radians(c.camera_heading_sigma_deg) ** 2)
        off -= z_off  # the residuals, in place (their sign does not matter)
        self.logw += self._mixture(off, c.camera_offset_sigma_m, c.camera_outlier_span_m)
        if lane.end_m is not None:
            z = float(lane.end_m)
            sig = c.camera_end_sigma_m + c.camera_end_sigma_rel * z
            r = np.subtract(z, end, out=end)
            if float(np.min(np.abs(r))) > 3.0 * sig:  # no particle within 3 sigma of where the markings end
                self._end_misses += 1
                if self._end_misses >= c.camera_reset_after:
                    r = self._reset_along(r, sig, piece, g)
            else:
                self._end_misses = 0
            self.logw += self._mixture(r, sig, c.camera_end_span_m)
        self.lane_readings += 1

    def _reset_along(self, r: np.ndarray, sig: float, piece: np.ndarray, g: _LaneGrid) -> np.ndarray:
        """Sensor resetting (Lenser and Veloso 2000) along the lane: the camera has seen the end of the markings
        where no particle is, ``camera_reset_after`` readings in a row, so the cloud is lost along the road (an
        early fix far off, which the bias then explained). A tenth of the particles is moved along its lane to
        where the reading puts it, its bias mean moved back by as much (so that it predicts the same fixes);
        the reading's weights then choose between them and the rest. Returns the moved particles' new residuals."""
        n = len(self.x)
        pick = self.rng.choice(n, size=max(1, n // 10), replace=False)
        ok = pick[piece[pick] >= 0]
        d = -r[ok] + sig * self.rng.standard_normal(len(ok))  # forward by this much: the reading's end, jittered
        ux, uy = g.frame[piece[ok], 2], g.frame[piece[ok], 3]
        self.x[ok] += d * ux
        self.y[ok] += d * uy
        self.bx[ok] -= d * ux
        self.by[ok] -= d * uy
        r = r.copy()
        r[ok] += d
        self.along_resets += 1
        self._end_misses = 0
        return r

    def _mixture(self, r: np.ndarray, sigma: float, span: float) -> np.ndarray:
        """log of (1 - q) N(r; 0, sigma) + q / span, q the camera's wrong-reading share."""
        q = self.cfg.camera_outlier_prob
        np.square(r, out=r)
        r *= -0.5 / (sigma * sigma)
        r += math.log((1.0 - q) / (sigma * math.sqrt(2 * math.pi)))
        return np.logaddexp(r, math.log(q / span), out=r)

    def _correct_heading(self, measured: float, var: float) -> None:
        """The heading's Kalman update by a measured heading of variance ``var``, gated (a jump is ignored)."""
        z = (measured - self.heading + math.pi) % (2 * math.pi) - math.pi
        s_h = self.heading_var + var
        if z * z / s_h <= GATE_CHI2_1:
            k = self.heading_var / s_h
            self.heading += k * z
            self.heading_var *= 1.0 - k

    def _weights(self) -> np.ndarray:
        w = np.exp(self.logw - self.logw.max())
        return w / w.sum()

    def _resample(self) -> None:
        """Systematic resampling when the effective sample size falls under half the particles; leaves the
        normalised weights in ``self.w``."""
        w = self._weights()
        n = len(w)
        if 1.0 / float(w @ w) >= 0.5 * n:
            self.w = w
            self.logw = np.log(np.maximum(w, 1e-300))
            return
        cum = np.cumsum(w)
        cum[-1] = 1.0
        idx = np.searchsorted(cum, (self.rng.random() + np.arange(n)) / n)
        self.x, self.y = self.x[idx], self.y[idx]
        self.bx, self.by = self.bx[idx], self.by[idx]
        self.logw = np.zeros(n)
        self.w = np.full(n, 1.0 / n)
        if self.cfg.roughen:
            self._roughen()

    def _roughen(self) -> None:
        """Kernel jitter along the road after a resampling (a regularised particle filter with Liu and West's
        shrinkage, which keeps the cloud's mean and variance): each particle's position along the heading is
        pulled towards the mean by a = sqrt(1 - h^2) and jittered by h times the cloud's spread along, h = N^(-1/5)
        (0.33 at 256 particles). Without it every resampling copies particles, and along the road, where the
        fixes cannot tell the position from the bias, the copies drift to a few ancestors (measured: a cloud 0.04
        m wide along, 5 m from the truth); such a cloud cannot follow the lane camera's reading of where the
        markings end. Not across: there the ride's start pinned the cloud, and odometry keeps it."""
        n = len(self.x)
        ux, uy = math.cos(self.heading), math.sin(self.heading)
        # x.sum() / n is x.mean() and this is along.std(), the same operations without numpy's generic reduction
        # wrappers (a third of the cost at a few hundred particles; bit for bit the same)
        along = (self.x - self.x.sum() / n) * ux + (self.y - self.y.sum() / n) * uy
        dev = along - along.sum() / n
        spread = math.sqrt(float((dev * dev).sum()) / n)
        h = n ** -0.2
        d = (math.sqrt(1.0 - h * h) - 1.0) * along + h * spread * self.rng.standard_normal(n)
        self.x += d * ux
        self.y += d * uy

    def _estimate(self) -> tuple[float, float, float]:
        w = self.w
        h = (self.heading + math.pi) % (2 * math.pi) - math.pi
        return float(w @ self.x), float(w @ self.y), h

    def _check_on_map(self, fix) -> None:
        d = self.lanes.distance(fix[0], fix[1])
        if d > self.refuse_m:
            raise LocalizationError(
                f"{self.lanes.name}: the fix ({fix[0]:.1f}, {fix[1]:.1f}) is {d:.1f} m from the nearest of its "
                f"{len(self.lanes.starts)} lane pieces (refused beyond {self.refuse_m:.1f} m): this map is not "
                "where the scooter rides; load the map of this town")


def bundle_matcher(bundle, lanes: LaneMap) -> tuple[MapMatcher, str]:
    """The map matcher a bundle ships beside its policy, on ``lanes``, and its method (``map-matched+lane``: feed
    it the lane camera's readings): the filter, with the settings, that drew the images the policy was trained
    on. ``bundle``: a loaded Policy, a Bundle or its Manifest. A bundle without a ``localizer`` section (its
    training data was not drawn under map matching) is a one-line LocalizationError."""
    man = getattr(getattr(bundle, "bundle", bundle), "manifest", bundle)  # Policy -> Bundle -> Manifest
    section = getattr(man, "localizer", None)
    if section is None:
        raise LocalizationError(f"{getattr(man, 'name', None) or 'this bundle'}: its manifest has no localizer "
                                "section (its training data was not drawn under map matching); build a "
                                "MapMatcher with your own MapMatchConfig")
    return MapMatcher(lanes, section.map_match_config()), section.method

