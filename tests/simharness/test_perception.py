"""The scooter's perception: line of sight hides what stands behind a parked car or a wall, the detector misses and
blurs as its preset says, tracks start late and carry a velocity, and every run of an episode perceives the same."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from edgebc.runtime.actions import Action
from edgebc.simharness.env import DrivingEnv
from edgebc.simharness.world.actors import TrafficDensity
from edgebc.simharness.world.perception import EDGE_SIGMAS, PERCEPTION_PRESETS, SENSOR_AHEAD_M, Perception, sensor_view
from edgebc.simharness.world.town import t_junction

HAND = TrafficDensity(walkers_per_km=0.01)  # no background actor, but a Traffic to add actors to by hand
SIDE_ROUTE = ((1.75, 15.0), (1.75, 38.0))  # north on the side road


def _crossing_walker(env, behind_box: bool):
    """A walker starting 8 m ahead, 3.5 m right of the scooter's lane, crossing right to left at 1.2 m/s; with
    ``behind_box`` a 1.5 m tall parked car stands between it and the scooter."""
    x0, y0 = 1.75, 15.0
    if behind_box:
        env.traffic.add_static(x0 + 2.2, y0 + 5.5, math.pi / 2, 3.0, 1.8, 1.5)
    w = env.traffic.add_pedestrian(np.array([[x0 + 3.5, y0 + 8.0], [x0 - 4.0, y0 + 8.0]]), 1.2, active=True)
    return w


def _first_seen(env, walker, steps=60):
    for k in range(steps):
        env.step(Action.STOP)
        if walker.id in env.perception.visible_ids:
            return k, tuple(env.traffic.poses[walker.id])
    return None, None


def test_a_walker_behind_a_parked_car_is_not_perceived_until_it_has_line_of_sight():
    with DrivingEnv(t_junction(), traffic=HAND, yield_cue="perceived", perception="ideal") as env:
        env.reset(seed=0, options={"route": SIDE_ROUTE})
        walker = _crossing_walker(env, behind_box=True)
        k, pose = _first_seen(env, walker)
        assert k is not None and k > 8  # hidden for the first second
        # the sight line from the camera to the walker passes the car's left edge (x = 3.05) only once the walker is
        # within ~1.4 m of the lane centre; before that every frame hid it
        assert pose[0] < 3.7
        assert walker.id in {t.id for t in env.perception.reported}
        env.reset(seed=0, options={"route": SIDE_ROUTE})
        walker = _crossing_walker(env, behind_box=False)
        k_open, _ = _first_seen(env, walker)
        assert k_open == 0  # the same walker without the car: seen at once


def test_a_wall_hides_a_walker_and_the_camera_sees_only_its_field_of_view():
    wall = (6.0, 20.0, 1.0, 6.0)  # a building right of the side road, between the scooter and the walker
    with DrivingEnv(t_junction(walls=(wall,)), traffic=HAND, yield_cue="perceived", perception="ideal") as env:
        env.reset(seed=0, options={"route": SIDE_ROUTE})
        hidden = env.traffic.add_pedestrian(np.array([[9.0, 24.0], [9.0, 24.1]]), 0.0, active=False)
        behind = env.traffic.add_pedestrian(np.array([[1.75, 10.0], [1.75, 10.1]]), 0.0, active=False)
        env.step(Action.STOP)
        assert hidden.id not in env.perception.visible_ids
        assert behind.id in env.perception.visible_ids  # ideal: all round
    with DrivingEnv(t_junction(), traffic=HAND, yield_cue="perceived", perception="camera") as env:
        env.reset(seed=0, options={"route": SIDE_ROUTE})
        behind = env.traffic.add_pedestrian(np.array([[1.75, 10.0], [1.75, 10.1]]), 0.0, active=False)
        far = env.traffic.add_pedestrian(np.array([[1.75, 45.0], [1.75, 45.1]]), 0.0, active=False)
        env.step(Action.STOP)
        assert behind.id not in env.perception.visible_ids  # behind the camera
        assert far.id not in env.perception.visible_ids  # 30 m: beyond its 25 m
        assert env.perception.rays_cast == 0  # neither was a candidate, so no ray was cast
    with DrivingEnv(t_junction(), traffic=HAND, yield_cue="perceived", perception="surround") as env:
        env.reset(seed=0, options={"route": SIDE_ROUTE})
        behind = env.traffic.add_pedestrian(np.array([[1.75, 10.0], [1.75, 10.1]]), 0.0, active=False)
        side = env.traffic.add_pedestrian(np.array([[-8.0, 15.0], [-8.0, 15.1]]), 0.0, active=False)
        far = env.traffic.add_pedestrian(np.array([[1.75, 45.0], [1.75, 45.1]]), 0.0, active=False)
        env.step(Action.STOP)
        # the camera's detector all round: behind and beside, but no further than its 25 m
        assert {behind.id, side.id} <= env.perception.visible_ids and far.id not in env.perception.visible_ids


class _FakeTraffic:
    """Walkers in the open (no occlusion to test), moving at constant velocity."""

    def __init__(self, starts, vel, kind="pedestrian"):
        self.starts, self.vel, self.t, self.kind = np.asarray(starts, float), np.asarray(vel, float), 0.0, kind
        self.actors = list(range(len(self.starts)))
        self.actor_of_body = {}

    def infos(self):
        xy = self.starts + self.vel * self.t
        yaw = math.atan2(self.vel[1], self.vel[0])
        size = (4.2, 1.8) if self.kind == "vehicle" else (0.7, 0.7)
        return [{"id": i, "kind": self.kind, "x": float(x), "y": float(y), "yaw": yaw, "vx": float(self.vel[0]),
                 "vy": float(self.vel[1]), "length": size[0], "width": size[1]} for i, (x, y) in enumerate(xy)]


@pytest.mark.parametrize("preset", ["camera", "degraded"])
def test_miss_rate_and_position_noise_match_the_preset(preset):
    spec = dataclasses.replace(PERCEPTION_PRESETS[preset], occlusion=False)
    per = Perception(spec)
    per.reset(np.random.default_rng(1))
    d = 10.0
    tr = _FakeTraffic([[d, y] for y in np.linspace(-1, 1, 20)], (0.0, 0.0))
    frames, seen, errs = 300, 0, []
    truth = {a["id"]: (a["x"], a["y"]) for a in tr.infos()}
    for _ in range(frames):
        per.update(None, tr, 0.0 - 0.3, 0.0, 0.0, 0.1)
        seen += len(per.detections)
        errs += [np.subtract(z, truth[i]) for i, z in per.detections.items()]
    miss = 1 - seen / (frames * 20)
    n = frames * 20
    assert abs(miss - spec.miss_prob) < 3 * math.sqrt(spec.miss_prob * (1 - spec.miss_prob) / n) + 1e-9
    sigma = spec.sigma_m + spec.sigma_rel * d
    std = np.std(np.array(errs), axis=0)
    assert np.all(np.abs(std / sigma - 1) < 0.05)


def test_a_track_starts_after_its_confirming_detections_and_tracks_the_velocity():
    spec = dataclasses.replace(PERCEPTION_PRESETS["camera"], occlusion=False, miss_prob=0.0)
    per = Perception(spec)
    per.reset(np.random.default_rng(2))
    tr = _FakeTraffic([[12.0, 3.0]], (0.0, -1.5))  # a walker crossing at 1.5 m/s
    first = None
    vel = []
    for k in range(40):
        tr.t = 0.1 * k
        reported = per.update(None, tr, -0.3, 0.0, 0.0, 0.1)
        if reported and first is None:
            first = k
        if k >= 20:
            vel.append((reported[0].vx, reported[0].vy))
    assert first == spec.confirm_hits - 1  # the third detection starts the track, not the first
    vx, vy = np.mean(vel, axis=0)
    assert abs(vy + 1.5) < 0.3 and abs(vx) < 0.3


class _Vanishing(_FakeTraffic):
    """_FakeTraffic whose walkers the detector stops seeing from ``gone_t`` on (hidden where it looks)."""

    gone_t = math.inf

    def infos(self):
        return [] if self.t >= self.gone_t else super().infos()


def _frames_kept(spec, scooter_x, gone_t=math.inf):
    """Frames a standing walker's confirmed track outlives its last detection: the scooter stands at x = 0 for
    1 s, then at ``scooter_x`` (the walker 4 m to its left at x = 5)."""
    per = Perception(dataclasses.replace(spec, occlusion=False, miss_prob=0.0, sigma_m=0.0, sigma_rel=0.0))
    per.reset(np.random.default_rng(0))
    tr = _Vanishing([[5.0, 4.0]], (0.0, 0.0))
    tr.gone_t = gone_t
    last = None
    for k in range(60):
        tr.t = 0.1 * k
        x = 0.0 if k < 10 else scooter_x
        per.update(None, tr, x, 0.0, 0.0, 0.1)
        if per.detections:
            last = k
        elif not per.reported:
            return k - last - 1
    return None


def test_a_track_that_leaves_the_field_of_view_is_remembered_for_memory_frames_one_hidden_in_it_is_not():
    camera = PERCEPTION_PRESETS["camera"]
    assert camera.memory_frames == 20 and PERCEPTION_PRESETS["degraded"].memory_frames == 20
    remembering = camera
    # Passing it, the scooter at x = 4.5 sees the walker at 83 degrees, outside the camera's 60 degree half angle.
    assert _frames_kept(dataclasses.replace(camera, memory_frames=0), 4.5) == camera.coast_frames
    assert _frames_kept(remembering, 4.5) == 20
    # Not detected where the camera looks (hidden, or gone): no memory, the usual coast.
    assert _frames_kept(remembering, 0.0, gone_t=1.0) == camera.coast_frames
    # All round there is no edge of the view to leave.
    assert _frames_kept(dataclasses.replace(PERCEPTION_PRESETS["surround"], memory_frames=20), 0.0,
                        gone_t=1.0) == camera.coast_frames
    with pytest.raises(ValueError, match="memory_frames"):
        dataclasses.replace(camera, memory_frames=-1)


def test_a_car_track_moves_along_the_car_s_heading_and_finds_its_speed():
    # Across its heading a car does not move: the detector's noise there is not velocity (it made a crossing
    # car's track drift sideways into the scooter's path or out of it).
    spec = dataclasses.replace(PERCEPTION_PRESETS["camera"], occlusion=False, miss_prob=0.0)
    per = Perception(spec)
    per.reset(np.random.default_rng(3))
    tr = _FakeTraffic([[15.0, 12.0]], (0.0, -8.0), kind="vehicle")
    speeds, side = [], []
    for k in range(25):
        tr.t = 0.1 * k
        reported = per.update(None, tr, 0.0, 0.0, 0.0, 0.1)
        if k >= 15:
            speeds.append(-reported[0].vy)
            side.append(reported[0].vx)
    assert abs(np.mean(speeds) - 8.0) < 1.5, speeds
    assert np.abs(side).max() < 1e-9


def _standing_track_velocities(kind: str, tracker: str = "alpha_beta", frames: int = 200) -> list[tuple]:
    """Reported (vx, vy) of an actor standing 16 m ahead of the scooter, facing its way, frame by frame."""
    spec = dataclasses.replace(PERCEPTION_PRESETS["camera"], occlusion=False, miss_prob=0.0, tracker=tracker)
    per = Perception(spec)
    per.reset(np.random.default_rng(4))
    tr = _FakeTraffic([[16.0, 0.0]], (0.0, 0.0), kind=kind)  # yaw 0: the scooter's heading
    out = []
    for k in range(frames):
        tr.t = 0.1 * k
        reported = per.update(None, tr, 0.0, 0.0, 0.0, 0.1)
        out.append((reported[0].vx, reported[0].vy) if reported else None)
    return out


@pytest.mark.parametrize("tracker", ["alpha_beta", "imm"])
def test_a_standing_car_s_track_never_reverses_toward_the_scooter_queued_behind_it(tracker):
    # A car standing 16 m ahead in the scooter's lane, facing the way the scooter goes: the detector's metre of
    # noise is +-2 m/s of velocity, half of it backward, and a track reversing at 2 m/s closes 8 m within the
    # yielding rule's horizon (the scooter stood for good behind a queue). Cars do not reverse: no track may.
    car = [v for v in _standing_track_velocities("vehicle", tracker) if v is not None]
    assert len(car) > 150 and min(vx for vx, _ in car) >= 0.0 and max(abs(vy) for _, vy in car) < 1e-9


def test_a_car_s_forward_noise_is_the_filter_s_own_only_the_backward_part_is_cut():
    # The alpha-beta filter runs per axis, so a standing walker's track along x is the filter a car facing +x
    # runs (the same detections). The car reports exactly its positive part: clamping the filter's own state
    # instead would feed back and fatten the forward tail (a standing car's P(v > 2 m/s) from 0.19 to 0.29),
    # a crossing car at its stop line would seem to set off more often.
    car, walker = _standing_track_velocities("vehicle"), _standing_track_velocities("pedestrian")
    pairs = [(c[0], w[0]) for c, w in zip(car, walker) if c is not None]
    assert len(pairs) > 150 and any(w < -1.0 for _, w in pairs) and any(w > 1.0 for _, w in pairs)
    assert all(c == pytest.approx(max(w, 0.0), abs=1e-9) for c, w in pairs)


def _tracks(env, seed, steps):
    env.reset(seed=seed, options={"route_index": 0})
    out = []
    for _ in range(steps):
        info = env.step(env.expert_action())[4]
        out.append(info["tracks"])
    return out


def test_perception_depends_on_the_episode_seed_only_never_on_what_the_worker_ran_before():
    from edgebc.simharness.world.town import generate_town

    town = generate_town(0)
    with DrivingEnv(town, traffic="busy", yield_cue="perceived") as a, \
            DrivingEnv(town, traffic="busy", yield_cue="perceived") as b:
        _tracks(b, 3, 15)  # another episode first, as a worker with more episodes would
        ta, tb = _tracks(a, 7, 40), _tracks(b, 7, 40)
    assert ta == tb
    assert sum(len(t) for t in ta) > 0  # something was perceived


def _coast_limit_at(spec, distance, inside_by_m, hits=None):
    """``Perception._coast_limit`` for a track ``distance`` m from the sensor of a scooter at the origin facing +x,
    ``inside_by_m`` m (perpendicular; negative: beyond) inside the left edge of the field of view."""
    half = math.radians(spec.fov_deg / 2)
    angle = half - math.asin(max(-1.0, min(1.0, inside_by_m / distance)))
    point = (SENSOR_AHEAD_M + distance * math.cos(angle), distance * math.sin(angle))
    per = Perception(spec)
    per._pose = (0.0, 0.0, 0.0)
    hits = spec.confirm_hits if hits is None else hits
    return per._coast_limit(type("T", (), {"x": point[0], "y": point[1], "hits": hits})())


def test_the_track_memory_s_edge_is_the_detector_s_narrowed_by_the_track_s_uncertainty():
    """The detector sees to the cone's edge; a track may have left it when predicted within EDGE_SIGMAS of the
    detector's noise of that edge, inside or beyond it (the walker the camera bundle met turning at a crosswalk was
    predicted 2.1 m beside it, inside the view, while she stood just past its edge)."""
    camera = PERCEPTION_PRESETS["camera"]
    half = math.radians(camera.fov_deg / 2)
    point = (SENSOR_AHEAD_M + 10.0 * math.cos(half), 10.0 * math.sin(half))
    for p, inside in ((point, True), ((point[0], point[1] + 1e-6), False)):
        _, _, dist, in_cone = sensor_view(camera, 0.0, 0.0, 0.0, np.array([p]))
        assert bool(in_cone[0]) is inside and abs(dist[0] - 10.0) < 1e-6
    for d in (3.0, 10.0, 20.0):
        band = EDGE_SIGMAS * camera.sigma_at(d)
        assert _coast_limit_at(camera, d, -0.5) == camera.memory_frames  # beyond the edge
        assert _coast_limit_at(camera, d, 0.0) == camera.memory_frames  # on it
        assert _coast_limit_at(camera, d, 0.98 * band) == camera.memory_frames  # inside, within the band
        assert _coast_limit_at(camera, d, 1.02 * band) == camera.coast_frames  # deeper in: seen if there
        assert _coast_limit_at(camera, d, 0.0, hits=camera.confirm_hits - 1) == camera.coast_frames  # unconfirmed
    assert _coast_limit_at(camera, camera.range_m + 1.0, 0.0) == camera.coast_frames  # out of range: gone
    exact = dataclasses.replace(camera, sigma_m=0.0, sigma_rel=0.0)  # a track known exactly has no band
    assert _coast_limit_at(exact, 3.0, 0.05) == camera.coast_frames


def test_noisy_walkers_hidden_near_the_edge_of_the_view_are_kept_more_often_for_the_band(monkeypatch):
    """The scooter stands 1 s at x = 0, then at x = 2; a standing walker at (5, 4) is hidden from 1.5 s on, her
    bearing 4 degrees inside the 60 degree half angle (0.34 m at 4.8 m, under 2 sigma = 0.99 m). Her noisy track
    coasts on a noisy velocity, so over 40 seeds it sometimes drifts out of the view and sometimes deeper in: with
    the band, 31 of the 40 are kept the whole memory (18 without it)."""
    from edgebc.simharness.world import perception

    camera = dataclasses.replace(PERCEPTION_PRESETS["camera"], occlusion=False, miss_prob=0.0)

    def kept_whole_memory(seed):
        per = Perception(camera)
        per.reset(np.random.default_rng(seed))
        tr = _Vanishing([[5.0, 4.0]], (0.0, 0.0))
        tr.gone_t = 1.5
        for k in range(80):
            tr.t = 0.1 * k
            per.update(None, tr, 0.0 if k < 10 else 2.0, 0.0, 0.0, 0.1)
            if tr.t >= tr.gone_t and not per.reported:
                return k - 15 >= camera.memory_frames
        return False

    with_band = sum(kept_whole_memory(seed) for seed in range(40))
    monkeypatch.setattr(perception, "EDGE_SIGMAS", 0.0)
    without = sum(kept_whole_memory(seed) for seed in range(40))
    assert with_band >= 28 and without <= 22
