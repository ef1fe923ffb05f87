"""What edge-run shows people: a summary table (terminal and Markdown), a top-down PNG map per episode,
and optionally an MP4 of the path-image stream beside the map (OpenCV, mp4v)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from edgebc.runtime import tables

#: Marker style per event kind on the maps (matplotlib marker, colour).
EVENT_STYLE = {"collision": ("X", "red"), "red_light": ("s", "orange"), "stop_sign": ("D", "purple")}


# ---- tables -----------------------------------------------------------------------------------

def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, Mapping):
        return ", ".join(f"{k} {_fmt(x)}" for k, x in v.items()) or "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 10 else f"{v:.1f}"
    return str(v)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    return tables.markdown_table(header, rows, fmt=_fmt)


EPISODE_COLUMNS = (("episode", "id"), ("ok", "success"), ("end", "termination"), ("compl %", "completion_pct"),
                   ("DS", "driving_score"), ("coll", "collisions_n"), ("red", "red_lights"), ("stop", "stop_signs"),
                   ("offroad %", "offroad_pct"), ("lat max m", "lateral_dev_max_m"), ("time s", "time_s"))
AGGREGATE_ROWS = (("episodes", "episodes"), ("success rate %", "success_rate_pct"),
                  ("driving score (mean)", "driving_score_mean"), ("route completion % (mean)", "completion_mean_pct"),
                  ("collisions", "collisions"), ("collisions by object", "collisions_by_with"),
                  ("collisions / km", "collisions_per_km"),
                  ("red-light violations", "red_lights"), ("stop-sign violations", "stop_signs"),
                  ("infractions / km", "infractions_per_km"), ("off-road % (mean)", "offroad_mean_pct"),
                  ("lateral deviation max m", "lateral_dev_max_m"), ("km driven", "km_driven"),
                  ("episode endings", "terminations"))


def summary_markdown(results: Mapping) -> str:
    """The human summary of a results.json dict: config line, aggregate table, one row per episode."""
    cfg, agg = results.get("config", {}), results.get("aggregate", {})
    who = "expert" if cfg.get("expert") else cfg.get("bundle", "?")
    lines = [f"# edge-run: {who} on suite {cfg.get('suite', '?')}", "",
             f"latency in the loop: {_fmt(cfg.get('latency_ms'))} ms ({cfg.get('latency_source', '?')}), "
             f"control {_fmt(cfg.get('control_hz'))} Hz", "",
             markdown_table(("metric", "value"), [(name, agg.get(k)) for name, k in AGGREGATE_ROWS]), ""]
    eps = results.get("episodes", [])
    if eps:
        lines += [
            markdown_table([c for c, _ in EPISODE_COLUMNS], [[e.get(k) for _, k in EPISODE_COLUMNS] for e in eps]),
            "",
        ]
    timing = results.get("timing", {})
    if timing:
        lines += [
            f"harness speed: {_fmt(timing.get('steps_per_s_per_worker'))} control steps/s per worker "
            f"({_fmt(timing.get('realtime_factor_per_worker'))}x real time), "
            f"policy {_fmt(timing.get('act_ms_mean'))} ms/step, env {_fmt(timing.get('env_ms_mean'))} ms/step"
            + "".join(f", {k} {_fmt(v)}" for k, v in (timing.get("env_parts_ms_mean") or {}).items())
            + " (measured, not part of the score)",
            "",
        ]
    return "\n".join(lines)


def summary_terminal(results: Mapping) -> str:
    """A short table for the terminal: the aggregate rows only."""
    agg = results.get("aggregate", {})
    rows = [(name, _fmt(agg.get(k))) for name, k in AGGREGATE_ROWS]
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"  {name:<{w}}  {val}" for name, val in rows)


# ---- maps -------------------------------------------------------------------------------------


def _town_geometry(town) -> dict:
    """Roads (centreline, width), building and obstacle footprints (polygons), and where each traffic light and
    stop sign stands (on its road, just before the junction) from a ``TownLayout``."""

    def box(cx, cy, sx, sy, yaw):
        c, s = math.cos(yaw), math.sin(yaw)
        return [
            (cx + dx * c - dy * s, cy + dx * s + dy * c)
            for dx, dy in ((-sx / 2, -sy / 2), (sx / 2, -sy / 2), (sx / 2, sy / 2), (-sx / 2, sy / 2))
        ]

    roads = {r.id: r for r in town.roads}
    nodes = {n.id: n for n in town.nodes}

    def approach_point(ctrl) -> tuple[float, float]:
        r, n = roads[ctrl.road], nodes[ctrl.junction]
        pts = r.points if r.start == n.id else r.points[::-1]
        (x0, y0), (x1, y1) = pts[0], pts[1]
        d = math.hypot(x1 - x0, y1 - y0) or 1.0
        back = r.width / 2 + 1.0
        return x0 + (x1 - x0) / d * back, y0 + (y1 - y0) / d * back

    return {
        "roads": [([tuple(p) for p in r.points], float(r.width)) for r in town.roads],
        "buildings": [box(b.x, b.y, b.sx, b.sy, b.yaw) for b in town.buildings],
        "obstacles": [box(o.x, o.y, o.length, o.width, o.yaw) for o in town.obstacles],
        "lights": [approach_point(t) for t in town.traffic_lights],
        "stop_signs": [approach_point(t) for t in town.stop_signs],
    }


def plot_episode(
    path: str | Path, town, route_xy: Sequence, driven_xy: Sequence, events: Sequence[Mapping] = (), title: str = ""
) -> Path:
    """A top-down PNG: roads, buildings, obstacles, lights and stop signs, the route (dashed), the driven path,
    start/goal, and each counted infraction marked where it happened."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    from edgebc.runtime.atomic import atomic_write_bytes

    g = (
        _town_geometry(town)
        if town is not None
        else {"roads": [], "buildings": [], "obstacles": [], "lights": [], "stop_signs": []}
    )
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    try:
        ax.set_facecolor("#e8e8e8")
        for pts, width in g["roads"]:
            a = np.asarray(pts)
            # Road width in data units: linewidth is in points, so convert through the axis scale after limits are set.
            ax.plot(a[:, 0], a[:, 1], color="white", lw=1.0, solid_capstyle="round", zorder=1, gid=f"road:{width}")
        for poly in g["buildings"]:
            ax.add_patch(Polygon(poly, closed=True, fc="#9a9a9a", ec="#6a6a6a", lw=0.5, zorder=2))
        for poly in g["obstacles"]:
            ax.add_patch(Polygon(poly, closed=True, fc="#c87d32", ec="k", lw=0.5, zorder=3))
        if g["lights"]:
            a = np.asarray(g["lights"])
            ax.scatter(a[:, 0], a[:, 1], s=12, c="green", marker="o", zorder=4, label="traffic light")
        if g["stop_signs"]:
            a = np.asarray(g["stop_signs"])
            ax.scatter(a[:, 0], a[:, 1], s=14, c="darkred", marker="8", zorder=4, label="stop sign")
        r = np.asarray(route_xy, dtype=float).reshape(-1, 2)
        d = np.asarray(driven_xy, dtype=float).reshape(-1, 2)
        if len(r):
            ax.plot(r[:, 0], r[:, 1], "--", color="tab:blue", lw=1.2, zorder=5, label="route")
            ax.plot(*r[0], "o", color="tab:blue", ms=6, zorder=7)
            ax.plot(*r[-1], "*", color="tab:blue", ms=12, zorder=7, label="goal")
        if len(d):
            ax.plot(d[:, 0], d[:, 1], "-", color="black", lw=1.4, zorder=6, label="driven")
        for kind, (marker, colour) in EVENT_STYLE.items():
            ev = [e for e in events if e.get("kind") == kind]
            if ev:
                ax.scatter(
                    [e.get("x", 0.0) for e in ev],
                    [e.get("y", 0.0) for e in ev],
                    s=80,
                    marker=marker,
                    c=colour,
                    edgecolors="k",
                    zorder=8,
                    label=kind.replace("_", " "),
                )
        # Frame the route and the drive (with 25 m of town around them), not the whole town: short routes stay legible.
        everything = [tuple(p) for p in r] + [tuple(p) for p in d] or [p for pts, _ in g["roads"] for p in pts]
        if everything:
            a = np.asarray(everything)
            lo, hi = a.min(0) - 25, a.max(0) + 25
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        _scale_road_widths(fig, ax)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(title, fontsize=9)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, framealpha=0.8)
        import io

        buf = io.BytesIO()
        fig.savefig(buf, format="png", bbox_inches="tight")
    finally:
        plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def _scale_road_widths(fig, ax) -> None:
    """Give each road line its true width in metres (matplotlib line widths are in points)."""
    fig.canvas.draw()
    x0, x1 = ax.get_xlim()
    bbox = ax.get_window_extent()
    points_per_m = bbox.width / max(x1 - x0, 1e-6) * 72.0 / fig.dpi
    for line in ax.get_lines():
        gid = line.get_gid() or ""
        if gid.startswith("road:"):
            line.set_linewidth(max(float(gid[5:]) * points_per_m, 0.5))


# ---- video ------------------------------------------------------------------------------------


class EpisodeVideo:
    """An MP4 of the path-image stream (scaled up) beside a live top-down map, drawn with OpenCV per frame."""

    def __init__(self, path: str | Path, town, route_xy: Sequence, fps: float = 10.0, size: int = 320):
        import cv2

        self.path, self.size = Path(path), size
        self.tmp = self.path.with_name(f".{self.path.name}.partial.mp4")
        self.tmp.parent.mkdir(parents=True, exist_ok=True)
        self.writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (2 * size, size))
        g = _town_geometry(town) if town is not None else {"roads": [], "buildings": [], "obstacles": []}
        r = np.asarray(route_xy, dtype=float).reshape(-1, 2)
        allpts = np.asarray([p for pts, _ in g["roads"] for p in pts] + [tuple(p) for p in r] or [(0.0, 0.0)])
        self.lo = allpts.min(0) - 10
        span = max(float((allpts.max(0) + 10 - self.lo).max()), 1.0)
        self.scale = (size - 1) / span
        bg = np.full((size, size, 3), 232, np.uint8)
        for pts, width in g["roads"]:
            cv2.polylines(bg, [self._px(pts)], False, (255, 255, 255), max(1, int(round(width * self.scale))))
        for poly in g["buildings"]:
            cv2.fillPoly(bg, [self._px(poly)], (150, 150, 150))
        for poly in g.get("obstacles", []):
            cv2.fillPoly(bg, [self._px(poly)], (50, 125, 200))
        if len(r) > 1:
            cv2.polylines(bg, [self._px(r)], False, (200, 120, 30), 1)
        self.bg = bg
        self.driven: list[tuple[float, float]] = []

    def _px(self, pts) -> np.ndarray:
        a = (np.asarray(pts, dtype=float).reshape(-1, 2) - self.lo) * self.scale
        return np.stack([a[:, 0], self.size - 1 - a[:, 1]], 1).round().astype(np.int32)

    def add(self, obs: np.ndarray, x: float, y: float, label: str = "") -> None:
        import cv2

        self.driven.append((x, y))
        frame = np.empty((self.size, 2 * self.size, 3), np.uint8)
        frame[:, : self.size] = cv2.cvtColor(
            cv2.resize(obs, (self.size, self.size), interpolation=cv2.INTER_NEAREST), cv2.COLOR_GRAY2BGR
        )
        m = self.bg.copy()
        if len(self.driven) > 1:
            cv2.polylines(m, [self._px(self.driven)], False, (0, 0, 0), 2)
        cv2.circle(m, tuple(int(v) for v in self._px([(x, y)])[0]), 4, (0, 0, 255), -1)
        frame[:, self.size :] = m
        if label:
            cv2.putText(frame, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 0), 1, cv2.LINE_AA)
        self.writer.write(frame)

    def close(self, keep: bool = True) -> Path | None:
        import os

        self.writer.release()
        if keep and self.tmp.exists():
            os.replace(self.tmp, self.path)
            return self.path
        self.tmp.unlink(missing_ok=True)
        return None
