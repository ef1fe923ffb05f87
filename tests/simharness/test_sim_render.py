"""The path image: path pixels where the geometry puts them, the stop disc exactly when the scooter must stop."""

from __future__ import annotations

import numpy as np

from edgebc.runtime.actions import Action
from edgebc.runtime.imagespec import PATH_VALUE, STOP_VALUE, ImageSpec
from edgebc.simharness.env import DrivingEnv
from edgebc.simharness.world.render import PathRenderer
from edgebc.simharness.world.town import t_junction

STRAIGHT = np.stack([np.arange(0, 16, 1.5), np.zeros(11)], axis=1)


def test_camera_view_puts_waypoints_where_the_pinhole_projects_them():
    r = PathRenderer(ImageSpec(64, 64, "camera"))
    img = r.render(0.0, 0.0, 0.0, STRAIGHT)
    assert set(np.unique(img)) <= {0, PATH_VALUE}
    ((u, v),) = r.project(np.array([[4.5, 0.0]]))[0]
    assert img[int(round(v)), int(round(u))] == PATH_VALUE
    cols = np.flatnonzero(img.max(axis=0))
    assert abs(cols.mean() - r.cx) < 1.5  # a straight path stays in the middle
    # the same path seen by a scooter yawed 10 degrees to the right of it lies left of centre
    turned = r.render(0.0, 0.0, np.radians(-10), STRAIGHT)
    assert np.flatnonzero(turned.max(axis=0)).mean() < r.cx - 3
    # farther waypoints are higher up in the image
    (_, v_near), (_, v_far) = r.project(np.array([[2.0, 0.0], [12.0, 0.0]]))[0]
    assert v_far < v_near


def test_bev_view_is_metric_and_ego_centred():
    r = PathRenderer(ImageSpec(64, 64, "bev"))
    img = r.render(10.0, 5.0, np.pi / 2, STRAIGHT[:, ::-1] + [10.0, 5.0])  # facing +y, path along +y
    v = int(round(r.v0 - 6.0 * r.ppm))
    assert img[v, int(round(r.cx))] == PATH_VALUE
    assert img[:, :20].max() == 0 and img[:, -20:].max() == 0


def test_stop_disc_marks_the_stop_point_and_stays_in_frame():
    r = PathRenderer(ImageSpec(64, 64, "camera"))
    assert not (r.render(0, 0, 0, STRAIGHT) == STOP_VALUE).any()
    img = r.render(0, 0, 0, STRAIGHT, stop_xy=(4.0, 0.0))
    ((u, v),) = r.stop_pixel(0, 0, 0, (4.0, 0.0))
    assert img[int(round(v)), int(round(u))] == STOP_VALUE
    under = r.render(0, 0, 0, STRAIGHT, stop_xy=(0.1, 0.0))  # already below the camera's view
    assert (under == STOP_VALUE).any()


def test_stop_marker_appears_at_a_red_light_and_the_expert_waits_behind_the_line():
    # red from t=0 for 20 s, then green
    town = t_junction("light", light={"green_s": 10.0, "yellow_s": 3.0, "red_s": 20.0, "offset_s": 13.0})
    with DrivingEnv(town) as env:
        obs, info = env.reset(options={"route": ((-50.0, -1.75), (40.0, -1.75))})
        line_x = env.net.stop_lines[0].x
        waited = []
        for _ in range(600):
            obs, _, term, trunc, info = env.step(info["expert_action"])
            assert not info["events"], info["events"]
            if info["t"] < 19.5 and info["speed"] < 0.01 and info["t"] > 5:
                waited.append((obs, info))
            if term or trunc:
                break
        assert info["termination"] == "goal"
    assert waited, "the expert never stopped at the red light"
    obs, info = waited[-1]
    assert (obs == STOP_VALUE).any() and info["expert_action"] == Action.STOP and info["stop"] == "light"
    assert info["x"] + 0.5 < line_x  # the deck's front is behind the stop line


def test_footprints_filled_in_one_pass_paint_what_one_by_one_fills_paint():
    """render_path projects every footprint and trail polygon at once; the pixels must be those of filling
    them one at a time in the same order (later over earlier), including polygons cut by the near plane."""
    from edgebc.runtime.imagespec import ACTOR_VALUE, TRACK_TRAIL_VALUES, TRACK_VALUE
    from edgebc.simharness.world.perception import Track

    rng = np.random.default_rng(7)
    cut = 0
    for view in ("camera", "bev"):
        r = PathRenderer(ImageSpec(tracks=True, view=view))
        for _ in range(150):
            x, y, yaw = rng.uniform(-5, 5, 3)
            tracks = []
            for _ in range(int(rng.integers(1, 5))):
                car = rng.random() < 0.4
                t = Track(int(rng.integers(100)), "vehicle" if car else "pedestrian", x + rng.uniform(-6, 25),
                          y + rng.uniform(-12, 12), yaw=rng.uniform(-3, 3), length=4.5 if car else 0.7,
                          width=1.8 if car else 0.7)
                t.vx, t.vy = rng.uniform(-10, 10, 2)
                tracks.append(t)
            feet = [rng.uniform(-8, 20, (4, 2)) + (x, y) for _ in range(int(rng.integers(0, 3)))]
            got = r.render_path(x, y, yaw, np.zeros((0, 2)), feet, tracks)
            want = np.zeros_like(got)
            polys = [(c, ACTOR_VALUE) for c in feet]
            trail = r.spec.track_trail_s
            polys += [(t.corners(trail[k]), TRACK_TRAIL_VALUES[k])
                      for k in range(len(trail) - 1, -1, -1) for t in tracks]
            polys += [(t.corners(), TRACK_VALUE) for t in tracks]
            for corners, value in polys:
                r._fill_footprint(want, x, y, yaw, corners, value)
                ego = r.to_ego(x, y, yaw, corners)
                cut += view == "camera" and bool((ego[:, 0] < r._near_x).any() and (ego[:, 0] >= r._near_x).any())
            np.testing.assert_array_equal(got, want)
    assert cut > 20  # the near-plane clipping path was exercised
