"""The map-matched localizer in the simulator: the env hands it the town's lanes, the judge measures it (and its
figures do not depend on the worker count), edge-collect stores what it draws, and a map of somewhere else is
refused in one line."""
from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from test_run_closed_loop import turning_routes

from edgebc.runtime.dataset import load_dataset
from edgebc.runtime.localization import LaneMap, LocalizationError
from edgebc.simharness.collect import main as collect_main
from edgebc.simharness.env import DrivingEnv
from edgebc.simharness.judge.evaluate import RunConfig, evaluate
from edgebc.simharness.perturb import load_noise
from edgebc.simharness.world.localization import LOCALIZATION_PRESETS, LaneCamera, Localizer, lane_map


@pytest.fixture(scope="module")
def suite():
    return turning_routes(2)


@pytest.fixture(scope="module")
def runs(suite, tmp_path_factory):
    """The expert on the true pose, the image drawn from each localizer's estimate (map-matched twice: 1 and 2
    workers)."""
    out = {}
    for localizer, workers in (("fused", 1), ("map-matched", 1), ("map-matched", 2), ("map-matched+lane", 1),
                               ("map-matched+lane", 2)):
        noise, _ = load_noise("consumer", localizer)
        cfg = RunConfig(expert=True, plots=False, suite=suite.name, noise="consumer", noise_model=noise.to_dict())
        out[localizer, workers] = evaluate(suite, cfg, tmp_path_factory.mktemp(f"{localizer}-{workers}"),
                                           workers=workers)
    return out


def test_map_matching_keeps_the_drawn_path_in_its_lane_where_the_ekf_does_not(runs):
    fused, matched = runs["fused", 1], runs["map-matched", 1]
    f, m = fused["aggregate"], matched["aggregate"]
    assert m["lateral_error_mean_m"] < 0.6 * f["lateral_error_mean_m"]
    assert m["pose_error_mean_m"] < f["pose_error_mean_m"]
    ep = matched["episodes"][0]["localization"]
    assert ep["steps"] > 50 and 0 <= ep["path_off_lane_pct"] <= 100 and ep["pose_error_m"]["p95"] >= 0


@pytest.mark.parametrize("localizer", ["map-matched", "map-matched+lane"])
def test_the_localization_figures_do_not_depend_on_the_worker_count(runs, localizer):
    one, two = runs[localizer, 1], runs[localizer, 2]
    assert one["episodes"] == two["episodes"]
    keys = ("pose_error_mean_m", "lateral_error_mean_m", "path_off_lane_pct")
    assert all(one["aggregate"][k] == two["aggregate"][k] for k in keys)


def test_the_lane_camera_puts_the_estimate_where_across_the_lane_the_scooter_is(runs):
    m, c = runs["map-matched", 1]["aggregate"], runs["map-matched+lane", 1]["aggregate"]
    assert c["lateral_error_mean_m"] < 0.6 * m["lateral_error_mean_m"]
    assert c["pose_error_mean_m"] < m["pose_error_mean_m"]


def test_the_lane_camera_reads_its_lane_and_nothing_in_a_junction():
    """On a lane: the offset from its centre, the heading to it and where its markings end, as the map has them;
    on a connector through a junction: no reading."""
    env = DrivingEnv(None, town_seed=1)
    try:
        lanes = lane_map(env.net)
        spec = replace(LOCALIZATION_PRESETS["consumer"], localizer="map-matched+lane", lane_cam_sigma_m=0.0,
                       lane_cam_heading_deg=0.0, lane_cam_miss_prob=0.0, lane_cam_wrong_prob=0.0,
                       lane_cam_end_sigma_m=0.0, lane_cam_end_sigma_rel=0.0, lane_cam_end_scale=0.0)
        cam = LaneCamera(spec, lanes, np.random.default_rng(0))
        lane = max((s for s in env.net.segments if s.kind == "lane"), key=lambda s: len(s.points))
        p = lane.points
        k = len(p) // 2
        (x0, y0), (x1, y1) = p[k], p[k + 1]
        hdg = math.atan2(y1 - y0, x1 - x0)
        left = np.array([-math.sin(hdg), math.cos(hdg)])
        x, y = (p[k] + p[k + 1]) / 2 + 0.4 * left  # mid-piece, 0.4 m left of the centreline
        got = cam.read(0.0, float(x), float(y), hdg + 0.05)
        remaining = float(np.hypot(*np.diff(p[k:], axis=0).T).sum()) - math.hypot(x1 - x0, y1 - y0) / 2
        assert got.offset_m == pytest.approx(0.4, abs=0.01) and got.heading_rad == pytest.approx(0.05, abs=0.01)
        assert (got.end_m is None) == (remaining > spec.lane_cam_end_range_m)
        if got.end_m is not None:
            assert got.end_m == pytest.approx(remaining, abs=0.05)
        assert cam.read(0.01, float(x), float(y), hdg) is None  # not due: 10 readings a second
        conn = next(s for s in env.net.segments if s.kind == "connector" and len(s.points) > 4)
        q = conn.points
        j = len(q) // 2
        h = math.atan2(*(q[j + 1] - q[j])[::-1])
        assert cam.read(1.0, float(q[j][0]), float(q[j][1]), h) is None
        # near the end of a lane: where the markings end is read
        (xe, ye), (xp, yp) = p[-1], p[-2]
        u = np.array([xe - xp, ye - yp]) / math.hypot(xe - xp, ye - yp)
        got = cam.read(2.0, *(p[-1] - 5.0 * u), math.atan2(u[1], u[0]))
        assert got is not None and got.end_m == pytest.approx(5.0, abs=0.01)
    finally:
        env.close()


def test_a_map_of_somewhere_else_is_refused_in_one_line():
    env = DrivingEnv(None, town_seed=1)
    try:
        lanes = lane_map(env.net, "town 1 lanes")
        elsewhere = LaneMap(lanes.starts + 500.0, lanes.ends + 500.0, lanes.width, "town 1 lanes, moved 500 m")
        spec = replace(LOCALIZATION_PRESETS["consumer"], localizer="map-matched")
        route = env.route_for_index(0)
        x, y = route.start
        rng = np.random.default_rng(np.random.SeedSequence([0, 1]))
        Localizer(spec, lanes).reset(rng, 0.0, float(x), float(y), route.heading_at(0.0))  # its own map: fine
        with pytest.raises(LocalizationError) as e:
            Localizer(spec, elsewhere).reset(rng, 0.0, float(x), float(y), route.heading_at(0.0))
    finally:
        env.close()
    msg = str(e.value)
    assert "\n" not in msg and "moved 500 m" in msg and "from the nearest" in msg


def test_collect_stores_the_map_matched_image_and_the_true_label(tmp_path):
    args = ["--frames", "80", "--town-seed", "1", "--max-repeats", "1000", "--workers", "1"]
    assert collect_main(["--out", str(tmp_path / "fused"), *args, "--noise", "consumer", "--localizer", "fused"]) == 0
    assert collect_main(["--out", str(tmp_path / "mm"), *args, "--noise", "consumer",
                         "--localizer", "map-matched"]) == 0
    assert (tmp_path / "mm" / "labels.csv").read_text() == (tmp_path / "fused" / "labels.csv").read_text()
    a, b = (load_dataset(tmp_path / n, progress=False).images for n in ("fused", "mm"))
    assert np.mean([not np.array_equal(x, y) for x, y in zip(a, b)]) > 0.3
    meta = json.loads((tmp_path / "mm" / "meta.json").read_text())["perturbations"]
    assert meta["noise_model"]["localizer"] == "map-matched"
