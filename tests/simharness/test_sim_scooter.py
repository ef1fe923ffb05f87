"""The scooter: its generated URDF loads, and the physics respects e-scooter limits."""
from __future__ import annotations

import math

import numpy as np
import pytest

from edgebc.runtime.actions import Action
from edgebc.simharness.env import DrivingEnv
from edgebc.simharness.world.controls import controls_for
from edgebc.simharness.world.scooter import ScooterSpec, write_urdf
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
    assert speeds[9] == pytest.approx(SPEC.max_accel * 1.0, abs=0.3)  # 1 s after starting


def test_braking_distance_from_20_kmh_is_within_physics_bounds(straight_env):
    infos = _drive(straight_env, [Action.FORWARD] * 60 + [Action.STOP] * 30)
    before = infos[59]
    assert before["speed"] == pytest.approx(SPEC.top_speed, rel=0.02)
    stopped = next(i for i in infos[60:] if abs(i["speed"]) < 0.02)
    dist = math.hypot(stopped["x"] - before["x"], stopped["y"] - before["y"])
    v = before["speed"]
    assert dist <= v * v / (2 * 3.5)  # the floor: at least 3.5 m/s^2
    assert dist >= v * v / (2 * 1.5 * 9.81)  # no tyre brakes harder than its grip
    assert abs(stopped["yaw"]) < 0.05  # a straight stop, no spin-out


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
