"""``DrivingEnv`` in gymnasium's registry: ``gymnasium.make("edgebc/ScooterTown-v0", town=..., ...)`` builds it
(keyword arguments are ``DrivingEnv``'s), so RL libraries that take an env id find the town without glue.

Registered when ``edgebc.simharness`` is imported, as gymnasium asks of third-party packages
(``gymnasium.register_envs(edgebc.simharness)`` keeps linters from calling that import unused), or in one go
with ``gymnasium.make("edgebc.simharness:edgebc/ScooterTown-v0")``. The env ends its own episodes (goal,
deviation, blocked, and a timeout scaled to the route, reported as truncation), so no TimeLimit is added.
"""
from __future__ import annotations

ENV_ID = "edgebc/ScooterTown-v0"


def register() -> bool:
    """Register ``ENV_ID`` once; False where gymnasium (the ``sim`` extra) is not installed."""
    try:
        import gymnasium
    except ImportError:
        return False
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="edgebc.simharness.env:DrivingEnv")
    return True
