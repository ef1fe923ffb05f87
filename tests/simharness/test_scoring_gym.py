"""DrivingEnv through gymnasium's registry: made by id, and clean under gymnasium's own env checker."""
from __future__ import annotations

import warnings

import pytest

gymnasium = pytest.importorskip("gymnasium")
pytest.importorskip("pybullet")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import edgebc.simharness  # noqa: E402,F401  (registers the env)
from edgebc.simharness.env import DrivingEnv  # noqa: E402
from edgebc.simharness.gym_registration import ENV_ID  # noqa: E402
from edgebc.simharness.world.town import generate_town  # noqa: E402


def test_make_by_id_builds_a_driving_env_and_passes_check_env():
    env = gymnasium.make(ENV_ID, town=generate_town(0, "small"), control_hz=5.0)
    try:
        assert isinstance(env.unwrapped, DrivingEnv) and env.unwrapped.control_hz == 5.0
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # any complaint of the checker fails the test
            check_env(env.unwrapped)
        obs, info = env.reset(seed=3)
        assert env.observation_space.contains(obs) and "speed" in info
    finally:
        env.close()


def test_make_with_the_module_prefix_imports_and_registers():
    env = gymnasium.make(f"edgebc.simharness:{ENV_ID}", town=generate_town(0, "small"))
    env.close()
