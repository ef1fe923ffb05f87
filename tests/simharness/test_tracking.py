"""The IMM tracker: its array algebra is filterpy's IMMEstimator, a standing walker reads as standing, a crossing
one as crossing, and specs that name no tracker keep the alpha-beta filter they were recorded with."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from filterpy.kalman import IMMEstimator, KalmanFilter

from edgebc.simharness.world import tracking
from edgebc.simharness.world.perception import PERCEPTION_PRESETS, Perception, PerceptionSpec

DT = 0.1


def _filterpy_imm(z0, r, speed_sigma, accel_sigma, M):
    F, Q = tracking.model_matrices(DT, accel_sigma)
    filters = []
    for m in (tracking.STILL, tracking.MOVING):
        f = KalmanFilter(dim_x=4, dim_z=2)
        f.F, f.Q, f.R = F[m].copy(), Q[m].copy(), np.eye(2) * r
        f.H = np.hstack([np.eye(2), np.zeros((2, 2))])
        f.x = np.array([z0[0], z0[1], 0.0, 0.0])
        f.P = np.diag([r, r, speed_sigma ** 2, speed_sigma ** 2])
        filters.append(f)
    return IMMEstimator(filters, list(tracking.INIT_MU), M)


def test_the_batched_imm_equals_filterpy_s_imm_estimator_track_by_track():
    rng = np.random.default_rng(0)
    M = tracking.switch_matrix(0.05, 0.01)
    F, Q = tracking.model_matrices(DT, 2.0)
    # three walkers: standing, crossing, setting off after 1 s; one noise variance each
    truth = [lambda t: (8.0, 2.0), lambda t: (10.0, 3.0 - 1.4 * t), lambda t: (6.0 + 1.2 * max(0.0, t - 1.0), -1.0)]
    r = np.array([0.5, 0.8, 0.3]) ** 2
    noise = rng.normal(0, 1, (40, 3, 2)) * np.sqrt(r)[:, None]
    zs = np.array([[truth[i](k * DT) for i in range(3)] for k in range(40)]) + noise
    refs = [_filterpy_imm(zs[0, i], r[i], 1.5, 2.0, M) for i in range(3)]
    x, P, mu = (np.stack(a) for a in zip(*[tracking.new_state(*zs[0, i], r[i], 1.5) for i in range(3)]))
    for k in range(1, 40):
        x, P, cbar = tracking.predict(x, P, mu, F, Q, M)
        x, P, mu = tracking.update(x, P, cbar, zs[k], r)
        for i, ref in enumerate(refs):
            ref.predict()
            ref.update(zs[k, i])
            np.testing.assert_allclose(mu[i], ref.mu, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(tracking.combine(x, mu)[i], ref.x, rtol=1e-9, atol=1e-9)
            for m in range(2):
                np.testing.assert_allclose(P[i, m], refs[i].filters[m].P, rtol=1e-9, atol=1e-12)
    # and the models did disagree: the standing walker is likelier standing, the two that walk are moving
    assert mu[0, tracking.STILL] > 0.5 and mu[1, tracking.MOVING] > 0.9 and mu[2, tracking.MOVING] > 0.9


class _Walker:
    """One walker 10 m ahead that stands for ``t0`` seconds, then crosses at 1.4 m/s."""

    actors = [0]
    actor_of_body: dict = {}

    def __init__(self, t0):
        self.t, self.t0 = 0.0, t0

    def infos(self):
        moving = self.t > self.t0
        y = 3.0 - 1.4 * max(0.0, self.t - self.t0)
        return [{"id": 0, "kind": "pedestrian", "x": 10.0, "y": y, "yaw": -math.pi / 2, "vx": 0.0,
                 "vy": -1.4 if moving else 0.0, "length": 0.7, "width": 0.7}]


def _speeds(tracker, seed, t0=3.0, frames=70):
    spec = dataclasses.replace(PERCEPTION_PRESETS["camera"], occlusion=False, tracker=tracker)
    per, w, out = Perception(spec), _Walker(t0), []
    per.reset(np.random.default_rng(seed))
    for k in range(frames):
        w.t = k * DT
        rep = per.update(None, w, -0.3, 0.0, 0.0, DT)
        out.append((rep[0].vx, rep[0].vy) if rep else (0.0, 0.0))
    return np.array(out)


def test_a_standing_walker_reads_as_standing_and_a_crossing_one_as_crossing():
    imm = np.array([_speeds("imm", s) for s in range(20)])
    ab = np.array([_speeds("alpha_beta", s) for s in range(20)])
    standing = slice(10, 30)  # 1-3 s: standing, tracked
    crossing = slice(50, 70)  # 2-4 s after it set off
    imm_still = np.hypot(imm[:, standing, 0], imm[:, standing, 1]).mean()
    ab_still = np.hypot(ab[:, standing, 0], ab[:, standing, 1]).mean()
    assert imm_still < 0.35 and ab_still > 1.2  # the alpha-beta filter's standing walker is noise
    assert -imm[:, crossing, 1].mean() == pytest.approx(1.4, abs=0.2)
    # it is seen to set off within about a second: the reported speed passes half the pace
    start = [np.flatnonzero(-run[30:, 1] > 0.7)[0] * DT for run in imm]
    assert np.median(start) < 1.5


def test_a_track_that_misses_frames_coasts_on_the_predicted_model_probabilities():
    spec = dataclasses.replace(PERCEPTION_PRESETS["camera"], occlusion=False, miss_prob=0.0, tracker="imm")
    per, w = Perception(spec), _Walker(0.0)
    per.reset(np.random.default_rng(4))
    for k in range(20):
        w.t = k * DT
        per.update(None, w, -0.3, 0.0, 0.0, DT)
    tr = per.tracks[0]
    mu = tr.imm[2].copy()
    w.actors = []  # out of the world for a frame: no detection
    per.update(None, w, -0.3, 0.0, 0.0, DT)
    M = tracking.switch_matrix(spec.start_prob, spec.stop_prob)
    np.testing.assert_allclose(per.tracks[0].imm[2], mu @ M)
    assert per.tracks[0].missed == 1


def test_specs_recorded_before_the_imm_keep_their_alpha_beta_filter():
    assert PerceptionSpec().tracker == "alpha_beta"  # a spec dict without "tracker" loads as it ran
    assert PerceptionSpec(**{k: v for k, v in PERCEPTION_PRESETS["camera"].to_dict().items()
                             if k != "tracker"}).tracker == "alpha_beta"
    assert {p.tracker for p in PERCEPTION_PRESETS.values()} == {"alpha_beta"}  # see world.tracking: measured
    with pytest.raises(ValueError, match="tracker"):
        PerceptionSpec(tracker="kalman")
