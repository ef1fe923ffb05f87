"""The localization error models: on long seeded samples each one's statistics match its parameters, and the
fused (EKF) localizer is closer to the truth than the raw fixes on a scripted drive."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from edgebc.simharness.world.localization import (
    LOCALIZATION_PRESETS,
    GnssReceiver,
    LocalizationSpec,
    Localizer,
)

HZ = 10.0


def standing_errors(spec: LocalizationSpec, seconds: float, seed: int = 0) -> np.ndarray:
    """(x error, y error, yaw error) of the estimate every control step of a scooter standing at the origin."""
    loc = Localizer(spec)
    loc.reset(np.random.default_rng(seed), 0.0, 0.0, 0.0, 0.0)
    out = [loc.update(k / HZ, 0.0, 0.0, 0.0, 0.0, 0.0) for k in range(1, int(seconds * HZ))]
    return np.asarray(out)


def scripted_drive(spec: LocalizationSpec, seconds: float = 300.0, seed: int = 0, v: float = 4.0) -> np.ndarray:
    """Position error per control step along a weaving drive at ``v`` m/s."""
    loc = Localizer(spec)
    x = y = yaw = 0.0
    loc.reset(np.random.default_rng(seed), 0.0, x, y, yaw)
    errs = []
    for k in range(1, int(seconds * HZ)):
        t = k / HZ
        w = 0.3 * math.sin(0.05 * t)
        yaw += w / HZ
        x += v / HZ * math.cos(yaw)
        y += v / HZ * math.sin(yaw)
        ex, ey, _ = loc.update(t, x, y, yaw, v, w)
        errs.append(math.hypot(ex - x, ey - y))
    return np.asarray(errs)


def test_white_noise_and_heading_noise_have_their_sigma():
    spec = LocalizationSpec(sigma_m=2.1, heading_sigma_deg=3.0, fix_hz=HZ)
    e = standing_errors(spec, 2000)
    assert e[:, 0].std() == pytest.approx(2.1, rel=0.03) and e[:, 1].std() == pytest.approx(2.1, rel=0.03)
    assert abs(e[:, 0].mean()) < 0.05 and abs(e[:, 1].mean()) < 0.05
    assert np.degrees(e[:, 2]).std() == pytest.approx(3.0, rel=0.03)
    lag1 = np.corrcoef(e[:-1, 0], e[1:, 0])[0, 1]
    assert abs(lag1) < 0.03  # white: no memory from one fix to the next


def test_gauss_markov_bias_has_its_sigma_and_time_constant():
    tau = 2.0
    spec = LocalizationSpec(bias_sigma_m=1.0, bias_tau_s=tau, fix_hz=HZ)
    e = standing_errors(spec, 4000)[:, 0]
    assert e.std() == pytest.approx(1.0, rel=0.08)
    lag = int(tau * HZ)
    assert np.corrcoef(e[:-lag], e[lag:])[0, 1] == pytest.approx(math.exp(-1), abs=0.05)


def test_fix_rate_hold_and_dead_reckoning():
    spec = LocalizationSpec(sigma_m=0.5, fix_hz=2.0)
    e = standing_errors(spec, 100)
    changes = np.count_nonzero(np.any(np.diff(e, axis=0) != 0, axis=1))
    assert changes == pytest.approx(100 * 2.0, abs=2)  # a new pose at 2 Hz, held in between
    # Driving at 5 m/s with one fix a second: holding lags up to 5 m; dead reckoning follows the scooter.
    slow = LocalizationSpec(sigma_m=0.05, fix_hz=1.0)
    held = scripted_drive(slow, 60, v=5.0)
    reckoned = scripted_drive(replace(slow, between_fixes="dead-reckon"), 60, v=5.0)
    assert held.mean() == pytest.approx(5.0 * 0.45, rel=0.15)
    assert reckoned.mean() < 0.2 * held.mean()


@pytest.mark.parametrize("kind", ["dropout", "jump"])
def test_dropouts_and_jumps_happen_as_often_as_their_parameters_say(kind):
    p, hold_s, fix_hz = 0.02, 3.0, 5.0
    if kind == "dropout":
        spec = LocalizationSpec(sigma_m=0.01, fix_hz=fix_hz, dropout_prob=p, dropout_s=hold_s)
    else:
        spec = LocalizationSpec(sigma_m=0.01, fix_hz=fix_hz, jump_prob=p, jump_m=15.0, jump_s=hold_s)
    rx = GnssReceiver(spec, np.random.default_rng(3))
    fixes = [rx.fix(k / fix_hz, 0.0, 0.0, 0.0) for k in range(100_000)]
    if kind == "dropout":
        hit = np.array([f is None for f in fixes])
    else:
        hit = np.array([math.hypot(f[0], f[1]) > 7.5 for f in fixes])
        errs = np.array([math.hypot(f[0], f[1]) for f in fixes])[hit]
        assert errs.mean() == pytest.approx(15.0, abs=0.1)
    n = hold_s * fix_hz  # fixes one event covers
    assert hit.mean() == pytest.approx(p * n / (p * n + 1 - p), rel=0.08)
    starts = np.count_nonzero(hit[1:] & ~hit[:-1])
    assert starts / len(fixes) == pytest.approx(1 / (n + (1 - p) / p), rel=0.1)


def test_presets_carry_the_documented_parameters():
    P = LOCALIZATION_PRESETS
    assert P["none"].is_truth
    assert P["rtk"].sigma_m == 0.02 and P["dual-band"].sigma_m == 0.5
    assert (P["consumer"].sigma_m, P["consumer"].bias_sigma_m, P["consumer"].bias_tau_s) == (2.1, 1.0, 30.0)
    assert P["urban-canyon"].sigma_m == 5.0 and P["urban-canyon"].jump_prob > 0
    with pytest.raises(ValueError, match="fix_hz"):
        LocalizationSpec(fix_hz=0)


@pytest.mark.parametrize("preset", ["dual-band", "consumer", "urban-canyon"])
def test_fused_localizer_beats_the_raw_fixes_on_a_scripted_drive(preset):
    raw = scripted_drive(LOCALIZATION_PRESETS[preset])
    fused = scripted_drive(replace(LOCALIZATION_PRESETS[preset], localizer="fused"))
    assert fused.mean() < 0.7 * raw.mean(), (fused.mean(), raw.mean())
    assert np.percentile(fused, 95) < np.percentile(raw, 95)


def test_one_seed_gives_one_error_sequence():
    spec = replace(LOCALIZATION_PRESETS["urban-canyon"], localizer="fused")
    assert np.array_equal(scripted_drive(spec, 30, seed=5), scripted_drive(spec, 30, seed=5))
    assert not np.array_equal(scripted_drive(spec, 30, seed=5), scripted_drive(spec, 30, seed=6))


def test_the_env_draws_the_image_from_the_estimate_and_judges_on_the_truth():
    from edgebc.runtime.actions import Action
    from edgebc.simharness.env import DrivingEnv
    from edgebc.simharness.world.town import t_junction

    route = {"route": ((-75.0, -1.75), (75.0, -1.75))}
    actions = [Action.FORWARD] * 30 + [Action.LEFT] * 3 + [Action.FORWARD] * 10
    runs = {}
    for name, loc in (("truth", None), ("noisy", replace(LOCALIZATION_PRESETS["urban-canyon"], localizer="fused"))):
        env = DrivingEnv(t_junction(arm_m=80), localization=loc)
        try:
            obs, info = env.reset(seed=3, options=route)
            steps = [(obs, info)] + [env.step(a)[::4] for a in actions]
        finally:
            env.close()
        runs[name] = steps
    for (o_true, i_true), (o_noisy, i_noisy) in zip(runs["truth"], runs["noisy"]):
        err = i_noisy.pop("pose_error_m")
        assert i_noisy == i_true  # position, progress, expert label, events: all on the true pose
        assert err >= 0 and "pose_error_m" not in i_true
    differ = [not np.array_equal(a[0], b[0]) for a, b in zip(runs["truth"], runs["noisy"])]
    assert np.mean(differ) > 0.8  # the image is drawn from the estimate
