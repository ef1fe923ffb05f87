"""Who picks the action in closed loop: the expert, a loaded bundle, or either with its stop held
(``edgebc.runtime.stop_hold``) and/or behind the runtime safety filter."""
from __future__ import annotations

import numpy as np

from edgebc.runtime.actions import ACTIONS
from edgebc.runtime.decision import Decision
from edgebc.runtime.stop_hold import StopHold

from .runconfig import RunConfig

#: Frames timed at startup to set the default (median) in-loop latency.
LATENCY_PROBE_FRAMES = 30


class ExpertDriver:
    """The harness's rule-based expert, reading the true state: the sanity check of the judge itself."""

    name = "expert"

    def decide(self, obs: np.ndarray, env) -> tuple[int, float]:
        return int(env.expert_action()), 0.0


class PerceivedExpertDriver:
    """The expert's rule on the perceived tracks (the map's stops still known): the perception upper bound;
    ``hold``: with its yield held past the last conflict (``--expert-sees tracks-held``)."""

    def __init__(self, hold: bool = False):
        self.hold = hold
        self.name = "expert-on-tracks-held" if hold else "expert-on-tracks"

    def decide(self, obs: np.ndarray, env) -> tuple[int, float]:
        return int(env.perceived_expert_action(self.hold)), 0.0


class PolicyDriver:
    """A loaded bundle: sees only the path image."""

    def __init__(self, policy):
        self.policy = policy
        self.name = policy.name

    def decide(self, obs: np.ndarray, env) -> tuple[int, float]:
        d = self.policy.act(obs)
        self.last_probs = d.probs
        return d.action_id, d.latency_ms


class SafetyFilteredDriver:
    """Any driver behind ``edgebc.runtime.safety.SafetyFilter``, fed the env's range readings and true speed."""

    def __init__(self, inner, config: dict):
        from edgebc.runtime.policy import Decision
        from edgebc.runtime.safety import SafetyFilter, config_from_dict

        self.inner, self.name = inner, inner.name
        self.filter = SafetyFilter(getattr(inner, "policy", None), config_from_dict(config, "config.safety_filter"))
        self._decision, self._probs = Decision, np.zeros(len(ACTIONS), np.float32)

    def reset(self) -> None:
        self.filter.reset()
        if hasattr(self.inner, "reset"):
            self.inner.reset()

    def decide(self, obs: np.ndarray, env) -> tuple[int, float]:
        action, lat = self.inner.decide(obs, env)
        d = self.filter.filter(self._decision(ACTIONS[action], action, self._probs, lat), env.ranges, env.state.speed)
        return d.action_id, lat

    def extra(self) -> dict:
        """This episode's counts for ``EpisodeResult.extra`` (summed and reported per km by ``aggregate``)."""
        st = self.filter.stats()
        inner = self.inner.extra() if hasattr(self.inner, "extra") else {}
        return inner | {"safety_interventions_n": st["interventions"], "safety_override_steps_n": st["override_frames"],
                        "safety_speed_cap_steps_n": st["speed_cap_frames"]}


class StopHeldDriver:
    """Any driver with its ``stop`` held by ``edgebc.runtime.stop_hold.StopHold``, fed the env's clock and true
    speed (what a scooter's own clock and wheel odometry give it)."""

    def __init__(self, inner, config: dict):
        self.inner, self.name = inner, inner.name
        self.hold = StopHold(None, **config)
        self._probs = np.zeros(len(ACTIONS), np.float32)  # an expert's action is all the hold reads

    @property
    def last_probs(self):
        """The wrapped policy's probabilities of its last decision (None for the expert)."""
        return getattr(self.inner, "last_probs", None)

    def reset(self) -> None:
        self.hold.reset()

    def decide(self, obs: np.ndarray, env) -> tuple[int, float]:
        action, lat = self.inner.decide(obs, env)
        probs = self.last_probs  # the standoff release reads the policy's confidence (none: the expert)
        policy = getattr(self.inner, "policy", None)
        clear = None if policy is None else self.hold.clear_frame(policy, obs)
        d = self.hold.filter(Decision(ACTIONS[action], action, self._probs if probs is None else probs, lat),
                             env.state.speed, env.t, clear=clear)
        return d.action_id, lat

    def extra(self) -> dict:
        """This episode's counts for ``EpisodeResult.extra`` (summed and reported per km by ``aggregate``)."""
        st = self.hold.stats()
        out = {"stop_hold_holds_n": st["holds"], "stop_hold_steps_n": st["held_frames"]}
        return out if "released_frames" not in st else out | {"stop_hold_released_steps_n": st["released_frames"]}


def make_driver(cfg: RunConfig):
    """The run's driver: the policy (or expert), its stop held, then behind the safety filter, so the filter
    judges the command that would reach the motor and its own stops are never held."""
    driver = _make_driver(cfg)
    if cfg.stop_hold:
        driver = StopHeldDriver(driver, cfg.stop_hold)
    return SafetyFilteredDriver(driver, cfg.safety_filter) if cfg.safety_filter else driver


def _make_driver(cfg: RunConfig):
    if cfg.expert:
        if cfg.expert_sees.startswith("tracks"):
            return PerceivedExpertDriver(hold=cfg.expert_sees == "tracks-held")
        return ExpertDriver()
    from edgebc.runtime import load
    from edgebc.runtime.providers import ExecutionConfig

    providers = ExecutionConfig(**cfg.execution) if cfg.execution else None
    return PolicyDriver(
        load(
            cfg.bundle,
            threads=cfg.threads,
            trusted_keys=cfg.trusted_keys,
            allow_native=cfg.allow_native,
            providers=providers,
        )
    )


def median_latency_ms(policy, frames: int = LATENCY_PROBE_FRAMES) -> float:
    """The policy's median act() latency on a path-like image, after a short warm-up (rounded to 0.1 ms)."""
    return round(policy.median_act_ms(frames), 1)
