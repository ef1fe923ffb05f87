"""What a user sees of the safety figures: actor tracks and conflict points on the episode map, the safety rows
and the perturbations in force in summary.md and the terminal table, actors in the video's map."""
from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("matplotlib")
cv2 = pytest.importorskip("cv2")

from edgebc.simharness.judge import report  # noqa: E402
from edgebc.simharness.judge.scoring import Trace, aggregate, score_episode  # noqa: E402


def encounter_trace() -> Trace:
    """The scooter along +x at 5 m/s, a car head-on that stops 5 m short (a near miss) and a walker crossing
    far behind the scooter's path that it hits while at rest (counted, not at fault)."""
    tr = Trace()
    for i in range(20):
        k, moving = min(i, 12), i <= 12
        walker = {"id": 3, "kind": "pedestrian", "x": 2.0, "y": -4.0 + 0.3 * i, "yaw": math.pi / 2, "vx": 0.0,
                  "vy": 3.0, "length": 0.7, "width": 0.7}
        car = {"id": 7, "kind": "vehicle", "x": 20.0 - 0.5 * k, "y": 0.0, "yaw": math.pi, "vx": -5.0 if moving else 0,
               "vy": 0.0, "length": 4.5, "width": 1.8}
        events = [{"kind": "collision", "with": "pedestrian", "actor": 3, "t": 1.9, "x": 6.0, "y": 0.0,
                   "speed": 0.0, "at_fault": False}] if i == 19 else []
        tr.record({"t": 0.1 * i, "x": 0.5 * k, "y": 0.0, "yaw": 0.0, "speed": 5.0 if moving else 0.0,
                   "actors": [walker, car], "footprint_m": [1.0, 0.24], "events": events, "completion": i / 19,
                   "route_length_m": 6.0, "termination": "goal" if i == 19 else None})
    return tr


def pixels_near(img: np.ndarray, rgb, tol=30) -> int:
    return int((np.abs(img[..., :3].astype(int) - np.array(rgb)).max(-1) <= tol).sum())


def test_map_shows_actor_tracks_in_their_colours_and_marks_the_near_miss(tmp_path):
    from matplotlib.colors import to_rgb

    tr = encounter_trace()
    r = score_episode(tr, "enc")
    assert r.safety["near_misses_n"] == 1 and r.collisions[0]["conflict"] == [pytest.approx(4.0), pytest.approx(0.85)]
    route = [(0.0, 0.0), (6.0, 0.0)]
    args = (None, route, tr.path)
    plain = cv2.imread(str(report.plot_episode(tmp_path / "plain.png", *args)))[..., ::-1]
    marked = cv2.imread(str(report.plot_episode(tmp_path / "m.png", *args, list(r.collisions) + r.safety["near_misses"],
                                                actor_tracks=tr.actor_tracks())))[..., ::-1]
    for colour in (report.ACTOR_COLOURS["pedestrian"], report.ACTOR_COLOURS["vehicle"], "gold"):
        rgb = [round(255 * c) for c in to_rgb(colour)]
        assert pixels_near(marked, rgb) > pixels_near(plain, rgb) + 10, colour


def test_summary_shows_safety_figures_and_only_the_perturbations_set():
    r = score_episode(encounter_trace(), "enc")
    ep = r.to_dict()
    results = {"config": {"noise": "urban", "dynamics": "nominal", "latency_from": "/x/profile.json",
                          "latency_ms": 0.0, "control_hz": 10.0},
               "suite": {"scenarios": ["pedestrian_crossing"], "traffic": 20.0},
               "aggregate": aggregate([r]), "episodes": [ep]}
    md = report.summary_markdown(results)
    assert "perturbations in force: localization noise urban; latency replay profile.json; " \
           "scenario pedestrian_crossing; traffic 20" in md
    assert "dynamics" not in md.split("perturbations in force:")[1].splitlines()[0]
    assert "| near misses (TTC < 1 s) / km |" in md and "| min TTC s | 0.6 |" in md
    assert "| not-at-fault collisions by class | pedestrian 1, vehicle 0, static 0, building 0 |" in md
    term = report.summary_terminal(results)
    assert "perturbations" in term and "min TTC s" in term
    # a plain run shows no perturbation line
    assert "perturbations" not in report.summary_markdown({"config": {"noise": "none"}, "aggregate": {}})


def test_video_map_draws_the_actors(tmp_path):
    tr = encounter_trace()
    v = report.EpisodeVideo(tmp_path / "v.mp4", None, [(0.0, -5.0), (20.0, 5.0)], size=200)
    actors = [{"id": 7, "kind": "vehicle", "x": 10.0, "y": 0.0, "yaw": 0.0, "length": 4.5, "width": 1.8}]
    obs = np.zeros((32, 32), np.uint8)
    frames = []
    v.writer = type("Grab", (), {"write": lambda self, f: frames.append(f.copy()), "release": lambda self: None})()
    v.add(obs, 0.0, 0.0)
    v.add(obs, 0.0, 0.0, actors=actors)
    v.close(keep=False)
    assert pixels_near(frames[1][..., ::-1], report.ACTOR_BGR["vehicle"][::-1], 5) > \
        pixels_near(frames[0][..., ::-1], report.ACTOR_BGR["vehicle"][::-1], 5) + 20
    assert len(tr.actor_tracks()[7][1]) == 20


def test_old_results_render_with_their_collisions_counted_at_fault():
    old_ep = {"id": "e0", "success": False, "termination": "goal", "collisions_n": 2, "driving_score": 42.25}
    md = report.summary_markdown({"config": {}, "aggregate": {"episodes": 1, "collisions": 2}, "episodes": [old_ep]})
    row = next(line for line in md.splitlines() if line.startswith("| e0 "))
    cells = [c.strip() for c in row.strip("|").split("|")]
    header = [c.strip() for c in md.splitlines()[md.splitlines().index(row) - 2].strip("|").split("|")]
    assert cells[header.index("at fault")] == "2" and cells[header.index("TTC min s")] == "-"
    assert "| min TTC s | - |" in md
