"""The scooter: its generated URDF loads, and the physics respects e-scooter limits."""
from __future__ import annotations

import math

import numpy as np
import pytest

from edgebc.runtime.actions import Action
from edgebc.simharness.env import DrivingEnv
from edgebc.simharness.judge.safety_metrics import kinematics
from edgebc.simharness.world.controls import controls_for
from edgebc.simharness.world.scooter import SCOOTER_PRESETS, ScooterSpec, write_urdf
from edgebc.simharness.world.speed_profile import braking_distance, profile_step
from edgebc.simharness.world.town import t_junction

SPEC = ScooterSpec()


def test_urdf_loads_with_one_steerable_front_wheel_and_two_rear_wheels(tmp_path):
    import pybullet as p

    c = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(write_urdf(tmp_path / "scooter.urdf")), physicsClientId=c)
        joints = {p.getJointInfo(body, j, physicsClientId=c)[1].decode(): p.getJointInfo(body, j, physicsClientId=c)
                  for j in range(p.getNumJoints(body, physicsClientId=c))}
        assert set(joints) == {"steer", "front_wheel", "rear_left_wheel", "rear_right_wheel"}
        steer = joints["steer"]
        assert steer[2] == p.JOINT_REVOLUTE
        assert steer[8] == pytest.approx(-math.radians(30)) and steer[9] == pytest.approx(math.radians(30))
        mass = sum(p.getDynamicsInfo(body, link, physicsClientId=c)[0] for link in range(-1, 4))
        assert mass == pytest.approx(SPEC.mass)
    finally:
        p.disconnect(c)


@pytest.fixture(scope="module")
def straight_env():
    env = DrivingEnv(t_junction(arm_m=80))
    yield env
    env.close()


def _drive(env, actions):
    env.reset(options={"route": ((-75.0, -1.75), (75.0, -1.75))})
    return [env.step(a)[4] for a in actions]


def test_top_speed_and_acceleration_are_limited(straight_env):
    infos = _drive(straight_env, [Action.FORWARD] * 80)
    speeds = np.array([i["speed"] for i in infos])
    assert speeds.max() <= SPEC.top_speed * 1.02  # 20 km/h
    assert speeds.max() >= SPEC.top_speed * 0.97
    accel = np.diff(speeds) * straight_env.control_hz
    assert accel.max() <= SPEC.max_accel * 1.1
    # 1 s after starting: the motor's ramp (service_jerk) has just reached full acceleration, v = jerk t^2 / 2
    assert speeds[9] == pytest.approx(SPEC.service_jerk * 1.0**2 / 2, abs=0.15)


def _stop_from_top_speed(env):
    """(distance to rest, speed when braking began, the infos) of a stop from 20 km/h on a straight."""
    infos = _drive(env, [Action.FORWARD] * 60 + [Action.STOP] * 40)
    before = infos[59]
    stopped = next(i for i in infos[60:] if abs(i["speed"]) < 0.02)
    return math.hypot(stopped["x"] - before["x"], stopped["y"] - before["y"]), before["speed"], infos


@pytest.mark.parametrize("preset", ["rider", "sport"])
def test_braking_distance_from_20_kmh_matches_the_chosen_deceleration(preset):
    spec = SCOOTER_PRESETS[preset]
    env = DrivingEnv(t_junction(arm_m=80), scooter=spec)
    try:
        dist, v, infos = _stop_from_top_speed(env)
    finally:
        env.close()
    assert v == pytest.approx(spec.top_speed, rel=0.02)
    # within 5 % of what the chosen brake (and its ramp) predicts: 7.99 m for the rider, 2.57 m for sport
    assert dist == pytest.approx(braking_distance(v, spec.brake_decel, spec.brake_jerk), rel=0.05)
    assert dist >= v * v / (2 * 1.5 * 9.81)  # no tyre brakes harder than its grip
    assert abs(infos[-1]["yaw"]) < 0.05  # a straight stop, no spin-out


def test_the_rider_scooter_brakes_gentler_than_the_sport_preset_and_never_harder_than_the_rider_holds():
    rider, sport = SCOOTER_PRESETS["rider"], SCOOTER_PRESETS["sport"]
    assert SPEC == rider and sport.brake_decel == 6.0 and sport.brake_jerk is None
    assert rider.brake_decel <= 3.5 and rider.service_decel < rider.brake_decel
    assert rider.braking_distance(20 / 3.6) > 3 * sport.braking_distance(20 / 3.6)


def test_jerk_never_exceeds_the_limit_in_a_scripted_stop(straight_env):
    sc = straight_env.world.scooter
    straight_env.reset(options={"route": ((-75.0, -1.75), (75.0, -1.75))})
    cmd, speeds, t = [], [], []
    for a in [Action.FORWARD] * 50 + [Action.STOP] * 40 + [Action.FORWARD] * 10 + [Action.STOP] * 20:
        info = straight_env.step(a)[4]
        cmd.append(sc.v_cmd)
        speeds.append(info["speed"])
        t.append(info["t"])
    # the commanded profile, sampled at the control rate: its second difference is the jerk it asks
    dt = 1.0 / straight_env.control_hz
    jerk_cmd = np.abs(np.diff(cmd, 2)) / dt**2
    assert jerk_cmd.max() <= SPEC.brake_jerk * (1 + 1e-6)
    # and what the judge measures on the deck (nuPlan's filtered derivatives) stays within it too
    kin = kinematics(np.array(t), np.array(speeds), np.zeros(len(t)))
    assert np.abs(kin["lon_jerk"]).max() <= SPEC.brake_jerk * 1.1
    assert kin["lon_accel"].min() >= -SPEC.brake_decel * 1.05


def test_the_profile_lands_on_its_target_within_the_jerk_limit():
    for v0, target, a0 in ((20 / 3.6, 0.0, 0.0), (0.5, 0.0, 0.0), (3.0, 20 / 3.6, -2.0), (2.9, 3.0, 2.0)):
        v, a, vs, dt = v0, a0, [v0], 1 / 60
        for _ in range(600):
            v, a = profile_step(v, a, target, 2.0, 3.0, 3.0, dt)
            vs.append(v)
        assert v == target and a == 0.0
        acc = np.diff(vs) / dt
        assert np.abs(np.diff(acc)).max() / dt <= 3.0 + 1e-6
        assert acc.min() >= -3.0 - 1e-9 and acc.max() <= 2.0 + 1e-9


def test_steering_is_limited_in_angle_and_rate(straight_env):
    straight_env.reset(options={"route": ((-75.0, -1.75), (75.0, -1.75))})
    sc = straight_env.world.scooter
    straight_env.step(Action.LEFT)
    assert sc.steer_angle() <= SPEC.steer_rate * 0.1 + 1e-3
    for _ in range(10):
        straight_env.step(Action.LEFT)
    assert sc.steer_angle() == pytest.approx(SPEC.max_steer, abs=math.radians(1))
    # at speed, a turn command keeps lateral acceleration under the cap
    t = controls_for(Action.LEFT, SPEC.top_speed, 50.0)
    assert SPEC.top_speed**2 * math.tan(abs(t.steer)) / SPEC.wheelbase <= SPEC.max_lateral_accel + 1e-6
