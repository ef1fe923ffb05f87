"""The path image, drawn with OpenCV from geometry (PyBullet's renderer is far too slow on a CPU).

``camera``: the waypoints on the ground seen through a pinhole camera at rider height, pitched down.
``bev``: an ego-centred top-down crop, the scooter at the bottom centre facing up.
The path is a white (255) polyline on black; when the scooter must stop, a filled disc of 128 marks
the stop point. A spec with ``actors`` also fills moving actors' footprints with 64, under the path,
so the path pixels (and the steering cue read from them) are the same with or without them. A spec with
``tracks`` draws the perceived tracks instead: each one's footprint (96) over a fading trail (80 .. 32) of
where its tracked velocity takes it over the next ``track_horizon_s`` (2.4 s; 1.2 s in specs without the
field), so one frame shows where an actor is going. A ``relative`` spec draws the trail relative to the scooter
running straight on at its own speed, so one frame also shows how fast the scooter closes on the actor.
The disc is kept inside the frame (clamped to the bottom edge if the point is
already under the camera), so an image always shows why its label is ``stop``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from edgebc.runtime.imagespec import (
    ACTOR_VALUE,
    PATH_VALUE,
    STOP_VALUE,
    TRACK_TRAIL_VALUES,
    TRACK_VALUE,
    ImageSpec,
)

_SHIFT = 4  # cv2 fixed-point bits: sub-pixel accurate lines
LOOKAHEAD_M = 4.5  # the expert steers toward the path where it crosses the ground this far ahead
_ONE = 1 << _SHIFT


@dataclass(frozen=True)
class CameraSpec:
    height_m: float = 1.4
    pitch_deg: float = 30.0  # down from horizontal
    hfov_deg: float = 80.0
    forward_m: float = 0.0  # camera position ahead of the deck centre
    bev_width_m: float = 16.0  # ground width covered by the bev view


class PathRenderer:
    """Renders path images for one ImageSpec; ``render(x, y, yaw, waypoints, stop_xy)``."""

    def __init__(self, spec: ImageSpec = ImageSpec(), camera: CameraSpec = CameraSpec()):
        self.spec = spec
        self.cam = camera
        h, w = spec.height, spec.width
        self.thickness = max(1, round(2 * w / 64))
        self.radius = max(2, round(3 * w / 64))
        self.f = (w / 2) / math.tan(math.radians(camera.hfov_deg) / 2)
        self.cx, self.cy = (w - 1) / 2, (h - 1) / 2
        th = math.radians(camera.pitch_deg)
        self._c, self._s = math.cos(th), math.sin(th)
        self.ppm = w / camera.bev_width_m
        self.v0 = h - 1 - self.radius
        # the ground's forward distance (ego x) where the camera's depth is 0.3 m: nearer points are clipped
        self._near_x = camera.forward_m + (0.3 - camera.height_m * self._s) / self._c

    def to_ego(self, x: float, y: float, yaw: float, pts: np.ndarray) -> np.ndarray:
        """World points -> ego frame (forward, left) of a scooter at (x, y, yaw)."""
        c, s = math.cos(yaw), math.sin(yaw)
        pts = np.asarray(pts, dtype=float)
        dx, dy = pts[:, 0] - x, pts[:, 1] - y
        out = np.empty((len(pts), 2))  # filled column by column: np.stack cost more than the arithmetic
        out[:, 0] = dx * c + dy * s
        out[:, 1] = -dx * s + dy * c
        return out

    def project(self, ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel (u, v) of ego-frame ground points and, for the camera, their depth (bev: depth = 1)."""
        X, Y = ego[:, 0], ego[:, 1]
        uv = np.empty((len(ego), 2))
        if self.spec.view == "bev":
            uv[:, 0] = self.cx - Y * self.ppm
            uv[:, 1] = self.v0 - X * self.ppm
            return uv, np.ones(len(ego))
        X = X - self.cam.forward_m
        h = self.cam.height_m
        z = X * self._c + h * self._s
        yd = -X * self._s + h * self._c
        zs = np.maximum(z, 1e-6)
        uv[:, 0] = self.cx - self.f * Y / zs
        uv[:, 1] = self.cy + self.f * yd / zs
        return uv, z

    def render(self, x: float, y: float, yaw: float, waypoints: np.ndarray, stop_xy=None) -> np.ndarray:
        img = self.render_path(x, y, yaw, waypoints)
        if stop_xy is not None:
            self.draw_stop(img, x, y, yaw, stop_xy)
        return img

    def render_path(self, x: float, y: float, yaw: float, waypoints: np.ndarray, footprints=(),
                    tracks=(), speed: float = 0.0) -> np.ndarray:
        """The path polyline (no stop disc), over the ``footprints`` (world-frame 4 x 2 corner arrays) and the
        perceived ``tracks`` (``perception.Track``: footprint and predicted trail) if any. ``speed`` (m/s, the
        scooter's own) moves a ``relative`` spec's trail back by where the scooter runs straight on in that time."""
        img = np.zeros(self.spec.shape, np.uint8)
        polys, values = list(footprints), [ACTOR_VALUE] * len(footprints)
        trail = self.spec.track_trail_s
        # a relative trail: each step moved back by the scooter's straight run in that time (none for absolute)
        own = (speed * math.cos(yaw), speed * math.sin(yaw)) if self.spec.track_motion == "relative" else None
        for k in range(len(trail) - 1, -1, -1):  # the far future first: nearer steps paint over it
            t = trail[k]
            run = (own[0] * t, own[1] * t) if own else None
            for tr in tracks:
                corners = tr.corners(t)
                polys.append(corners - run if run else corners)
                values.append(TRACK_TRAIL_VALUES[k])
        for tr in tracks:
            polys.append(tr.corners())
            values.append(TRACK_VALUE)
        if polys:
            self._fill_footprints(img, x, y, yaw, np.asarray(polys, float), values)
        ego = self.to_ego(x, y, yaw, waypoints)
        if self.spec.view == "camera":
            # keep depth >= 0.3 m: nearer points project far outside the frame and add nothing
            ego = _clip_near(ego, self._near_x)
        if len(ego) >= 2:
            uv, _ = self.project(ego)
            pts = np.rint(uv * _ONE).astype(np.int64)
            # cv2 clips lines to the frame itself (minimum/maximum: np.clip's wrapper cost more than the clip)
            pts = np.minimum(np.maximum(pts, -(1 << 20)), 1 << 20).astype(np.int32)
            cv2.polylines(img, [pts], False, PATH_VALUE, self.thickness, cv2.LINE_8, _SHIFT)
        return img

    def _fill_footprints(self, img: np.ndarray, x: float, y: float, yaw: float, polys: np.ndarray,
                         values: list[int]) -> None:
        """Fill the four-corner ``polys`` (N x 4 x 2, world frame) with ``values`` in order (later ones paint over
        earlier ones). The same pixels as ``_fill_footprint`` one by one: every polygon wholly in front of the
        camera's near plane is moved and projected in one array operation (the element-wise arithmetic is the
        same), and only a polygon cut by the near plane goes through the clipping one at a time. A track with its
        trail is five polygons, which cost ~54 us each one by one."""
        n = len(polys)
        ego = self.to_ego(x, y, yaw, polys.reshape(-1, 2))
        whole = np.ones(n, bool)
        if self.spec.view == "camera":
            whole = (ego[:, 0] >= self._near_x).reshape(n, 4).all(axis=1)
        pts = np.zeros((n, 4, 2), np.int32)
        if whole.any():
            rows = np.repeat(whole, 4)
            uv, _ = self.project(ego[rows])
            pts[whole] = np.clip(np.round(uv * _ONE), -(1 << 20), 1 << 20).astype(np.int32).reshape(-1, 4, 2)
        for i in range(n):
            if whole[i]:
                cv2.fillPoly(img, [pts[i]], values[i], cv2.LINE_8, _SHIFT)
            else:
                self._fill_footprint(img, x, y, yaw, polys[i], values[i])

    def _fill_footprint(self, img: np.ndarray, x: float, y: float, yaw: float, corners: np.ndarray,
                        value: int = ACTOR_VALUE) -> None:
        ego = self.to_ego(x, y, yaw, corners)
        if self.spec.view == "camera":
            ego = _clip_polygon_near(ego, self._near_x)
        if len(ego) < 3:
            return
        uv, _ = self.project(ego)
        pts = np.clip(np.round(uv * _ONE), -(1 << 20), 1 << 20).astype(np.int32)
        cv2.fillPoly(img, [pts], value, cv2.LINE_8, _SHIFT)

    def draw_stop(self, img: np.ndarray, x: float, y: float, yaw: float, stop_xy) -> np.ndarray:
        (u, v), = self.stop_pixel(x, y, yaw, stop_xy)
        cv2.circle(img, (int(round(u)), int(round(v))), self.radius, STOP_VALUE, -1, cv2.LINE_8)
        return img

    # ---- the steering cue, read back from the drawn pixels -----------------------------------
    def lookahead_row(self, ahead_m: float = LOOKAHEAD_M) -> int:
        """The image row where the ground ``ahead_m`` in front of the scooter appears."""
        (_, v), = self.project(np.array([[ahead_m, 0.0]]))[0]
        return min(max(int(round(v)), 0), self.spec.height - 1)

    def steer_threshold_px(self, ahead_m: float = LOOKAHEAD_M, deg: float = 4.0) -> float:
        """Column offset at the look-ahead row for a bearing of ``deg``, snapped to k/2 + 1/4 pixel:
        the offsets ``path_offset`` can return are multiples of 1/2, so none lies on the threshold."""
        (u, _), = self.project(np.array([[ahead_m, ahead_m * math.tan(math.radians(deg))]]))[0]
        return math.floor(abs(u - self.cx) * 2) / 2 + 0.25

    def path_offset(self, path_img: np.ndarray, row: int | None = None) -> float | None:
        """Median column of the path pixels in the look-ahead row minus the image centre (+ = right),
        taking the nearest row that has path pixels when that row has none; None for an empty image."""
        row = self.lookahead_row() if row is None else row
        mask = path_img == PATH_VALUE
        rows = np.flatnonzero(mask.any(axis=1))
        if not len(rows):
            return None
        r = rows[np.argmin(np.abs(rows - row) * 2 + (rows < row))]  # ties go to the row nearer the scooter
        cols = np.flatnonzero(mask[r])  # sorted: the median is the middle one (two), without np.median's sort
        n = len(cols)
        return (int(cols[(n - 1) // 2]) + int(cols[n // 2])) / 2 - self.cx

    def stop_pixel(self, x, y, yaw, stop_xy) -> np.ndarray:
        """Where the stop disc goes: the stop point's pixel, clamped into the frame."""
        ego = self.to_ego(x, y, yaw, np.asarray(stop_xy, dtype=float).reshape(1, 2))
        uv, z = self.project(ego)
        r = self.radius
        if z[0] <= 0.05:
            uv[0] = (self.cx, self.spec.height - 1 - r)
        uv[0, 0] = min(max(uv[0, 0], r), self.spec.width - 1 - r)
        uv[0, 1] = min(max(uv[0, 1], r), self.spec.height - 1 - r)
        return uv


def _clip_near(ego: np.ndarray, x_min: float) -> np.ndarray:
    """Drop the part of a polyline behind the camera's near plane (forward < x_min), cutting the crossing segment."""
    keep = ego[:, 0] >= x_min
    if keep.all():
        return ego
    if not keep.any():
        return ego[:0]
    out = []
    for i in range(len(ego)):
        if keep[i]:
            if i > 0 and not keep[i - 1]:
                a, b = ego[i - 1], ego[i]
                t = (x_min - a[0]) / (b[0] - a[0])
                out.append(a + t * (b - a))
            out.append(ego[i])
        elif i > 0 and keep[i - 1]:
            a, b = ego[i - 1], ego[i]
            t = (x_min - a[0]) / (b[0] - a[0])
            out.append(a + t * (b - a))
            break  # the path turned back behind us; what follows is out of view
    return np.asarray(out)


def _clip_polygon_near(poly: np.ndarray, x_min: float) -> np.ndarray:
    """The part of a convex polygon (ego frame) at forward >= x_min (Sutherland-Hodgman against one plane)."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[0] >= x_min, b[0] >= x_min
        if ina:
            out.append(a)
        if ina != inb:
            t = (x_min - a[0]) / (b[0] - a[0])
            out.append(a + t * (b - a))
    return np.asarray(out).reshape(-1, 2)
