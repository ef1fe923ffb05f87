"""One episode: the env a run config asks for, the loop that drives one route to its end, and its score."""
from __future__ import annotations

import functools
import time
from pathlib import Path

import numpy as np

from edgebc.runtime.actions import ACTIONS

from ..perturb import load_latency_replay
from . import report, rerunlog
from .localization_metrics import LocalizationTrace
from .runconfig import RunConfig
from .scoring import Trace, score_episode
from .suite import (
    RouteCase,
    make_env,
)


def image_spec_for(cfg: RunConfig):
    """The path images the env must render: a bundle's own spec (from its manifest), so a policy is never
    fed a view it was not trained on; for the expert ``cfg.image_spec``, or the env's default (None)."""
    from edgebc.runtime.imagespec import ImageSpec

    if cfg.bundle and not cfg.expert:
        from edgebc.runtime.manifest import read_manifest

        return ImageSpec.from_dict(read_manifest(cfg.bundle, verify=False)["image_spec"])
    return ImageSpec.from_dict(cfg.image_spec) if cfg.image_spec else None


def env_kwargs(cfg: RunConfig) -> dict:
    import msgspec

    from ..world.dynamics import DynamicsSpec
    from ..world.localization import LocalizationSpec

    kw = {"control_hz": cfg.control_hz, "action_latency_s": cfg.latency_ms / 1000.0, "max_time_s": cfg.max_time_s,
          "scooter": scooter_for(cfg)}
    if cfg.noise_model:
        kw["localization"] = msgspec.convert(cfg.noise_model, LocalizationSpec)
    if cfg.dynamics_model:
        kw["dynamics"] = msgspec.convert(cfg.dynamics_model, DynamicsSpec)
    if cfg.range_sensors:
        from ..world.sensors import RangeSensorSpec

        kw["range_sensors"] = RangeSensorSpec(**cfg.range_sensors)
    spec = image_spec_for(cfg)
    if spec is not None:
        kw["image_spec"] = spec
    return kw


def scooter_for(cfg: RunConfig):
    """The ScooterSpec a run drives: its recorded fields, else its preset."""
    from ..world.scooter import ScooterSpec, scooter_preset

    return ScooterSpec(**cfg.scooter_model) if cfg.scooter_model else scooter_preset(cfg.scooter)


def run_episode(case: RouteCase, cfg: RunConfig, driver, out_dir: Path | None = None, env=None,
                on_decide=None) -> dict:
    """Drive one route to its end and score it. Returns ``{"episode": ..., "timing": ...}``; the episode part
    depends only on the case and the config, the timing part is wall-clock measurement. ``on_decide(env, info,
    action)``, if given, is called each step between the decision and the step (``info`` the one the decision
    saw): a tracer's view of the judged loop itself (``bench.trace_episode``)."""
    own_env = env is None
    if own_env:
        env = make_env(case, **env_kwargs(cfg))
    replay = _replay_for(cfg.latency_from) if cfg.latency_from else None
    replay_rng = replay.rng(case.seed) if replay is not None else None
    replayed_ms: list[float] = []
    pose_err: list[float] = []
    trace = Trace()
    loc = LocalizationTrace()
    video = None
    act_s = env_s = 0.0
    parts_ms: dict[str, float] = {}
    if hasattr(driver, "reset"):
        driver.reset()
    try:
        t_start = time.perf_counter()
        obs, info = env.reset(seed=case.seed, options=case.reset_options())
        trace.record(info)
        loc.record(env)
        route_xy = _route_xy(env)
        if cfg.video and out_dir is not None:
            video = report.EpisodeVideo(out_dir / "videos" / f"{case.id}.mp4", env.town, route_xy, fps=cfg.control_hz)
            video.add(obs, trace.x[-1], trace.y[-1], actors=info.get("actors"))
        rlog = rerunlog.open_episode(cfg.rerun, out_dir, case.id, route_xy)
        while True:
            seen = obs
            t0 = time.perf_counter()
            action, lat_ms = driver.decide(obs, env)
            t1 = time.perf_counter()
            if cfg.per_frame_latency:
                env.action_latency_s = lat_ms / 1000.0
            elif replay is not None:
                replayed_ms.append(replay.draw_ms(replay_rng))
                env.action_latency_s = replayed_ms[-1] / 1000.0
            if on_decide is not None:
                on_decide(env, info, action)
            obs, _reward, terminated, truncated, info = env.step(action)
            if "pose_error_m" in info:
                pose_err.append(info["pose_error_m"])
            loc.record(env)
            t2 = time.perf_counter()
            act_s += t1 - t0
            env_s += t2 - t1
            for part, ms in getattr(env, "last_timing_ms", {}).items():  # the env's own split of its step
                parts_ms[part] = parts_ms.get(part, 0.0) + ms
            trace.record(info, action)
            if rlog is not None:
                rlog.step(len(trace.x) - 2, seen, info, action, rerunlog.probs_of(driver))
            if video is not None:
                video.add(obs, trace.x[-1], trace.y[-1], f"{info.get('t', 0.0):5.1f}s {ACTIONS[action]}",
                          actors=info.get("actors"))
            if terminated or truncated:
                if truncated and not trace.termination:
                    trace.termination = "timeout"
                break
        loop_s = time.perf_counter() - t_start
        if rlog is not None:
            rlog.close()
        result = score_episode(trace, case.id)
        if hasattr(driver, "extra"):
            result.extra.update(driver.extra())
        if loc.pose:
            result.extra["localization"] = loc.summary()
        if video is not None:
            video.close(keep=True)
            video = None
        if cfg.plots and out_dir is not None:
            status = "success" if result.success else result.termination
            report.plot_episode(
                out_dir / "maps" / f"{case.id}.png",
                env.town,
                route_xy,
                trace.path,
                _marked_events(result, trace),
                actor_tracks=trace.actor_tracks(),
                title=f"{case.id} ({driver.name}): {status}, completion {result.completion_pct:.0f}%, "
                f"DS {result.driving_score:.1f}",
            )
    finally:
        if video is not None:
            video.close(keep=False)
        if own_env:
            env.close()
    episode = {
        "id": case.id,
        "town_seed": case.town_seed,
        "route_index": case.route_index,
        "seed": case.seed,
        **({"scenario": case.scenario, "scenario_status": info.get("scenario_status")} if case.scenario else {}),
        **({"traffic": case.traffic} if case.traffic else {}),
        "start": [round(float(v), 3) for v in route_xy[0]],
        "goal": [round(float(v), 3) for v in route_xy[-1]],
        **result.to_dict(),
    }
    perturbation = _perturbation_record(env, replayed_ms, pose_err)
    if perturbation:
        episode["perturbation"] = perturbation
    steps = result.steps
    timing = {
        "id": case.id,
        "wall_s": round(loop_s, 4),
        "steps": steps,
        "act_ms_mean": round(1e3 * act_s / max(steps, 1), 4),
        "env_ms_mean": round(1e3 * env_s / max(steps, 1), 4),
        "env_parts_ms_mean": {k: round(v / max(steps, 1), 4) for k, v in parts_ms.items()},
        "sim_time_s": result.time_s,
    }
    return {"episode": episode, "timing": timing}


@functools.lru_cache(maxsize=4)
def _replay_for(path: str):
    return load_latency_replay(path)


def _perturbation_record(env, replayed_ms: list[float], pose_err: list[float]) -> dict:
    """What this episode's perturbations were and did: its plant, its pose error, its replayed latency."""
    out: dict = {}
    if getattr(env, "dynamics", None) is not None and env.plant is not None:
        out["dynamics"] = {k: env.plant.to_dict()[k] for k in ("mass_kg", "friction", "motor", "brake", "steer_rate")}
    if pose_err:
        e = np.asarray(pose_err)
        out["pose_error_m"] = {"mean": round(float(e.mean()), 4), "p95": round(float(np.percentile(e, 95)), 4),
                               "max": round(float(e.max()), 4)}
    if replayed_ms:
        x = np.asarray(replayed_ms)
        out["latency_ms"] = {"mean": round(float(x.mean()), 4), "p99": round(float(np.percentile(x, 99)), 4),
                             "max": round(float(x.max()), 4)}
    return out


def _route_xy(env) -> list[tuple[float, float]]:
    return [(float(x), float(y)) for x, y in env.route.waypoints]


def _marked_events(result, trace: Trace) -> list[dict]:
    """Events to mark on the map: the counted (deduplicated) collisions, near misses and every rule violation."""
    return (list(result.collisions) + list(result.safety.get("near_misses", []))
            + [e for e in trace.events if e.get("kind") in ("red_light", "stop_sign")])


class EnvCache:
    """The last few towns' envs, reused across episodes: building a town costs about a second, and
    ``reset`` rebuilds the PyBullet world exactly, so reuse does not change any result."""

    def __init__(self, cfg: RunConfig, size: int = 2):
        self.kwargs, self.size = env_kwargs(cfg), size
        self.envs: dict[tuple, object] = {}

    def get(self, case: RouteCase):
        env = self.envs.pop(case.town_key, None)
        if env is None:
            env = make_env(case, **self.kwargs)
        self.envs[case.town_key] = env  # most recently used last
        while len(self.envs) > self.size:
            self.envs.pop(next(iter(self.envs))).close()
        return env

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()
