"""``edge-collect``: drive the expert over routes and write a behavior-cloning dataset.

Routes come in pairs A->B and B->A so that left and right turns balance. Work is split by route
pair over worker processes or Ray tasks (``simharness.pool``); every pair has its own seed, and results
are written in pair order, so the dataset depends on ``--seed`` and the town, never on ``--workers``
or ``--backend``. With DART noise (``--dart-prob``) the executed steering is sometimes perturbed while
the label stays the expert's.

Town seeds 0..999 are for collection (the default is 0); 1000 and up are kept for closed-loop
evaluation, so a policy is judged in towns it never saw.

Perturbations (``--noise``, ``--localizer``, ``--dynamics``, ``--latency-from``, as in edge-run) are drawn
per episode from its seed. Under localization noise the stored image is the one a policy would see on
the road: the path drawn from the *estimated* pose. The label is the expert's decision on the *true*
state: its steering cue is read from a path image drawn from the true pose, which is never stored, and
it stops for the true stop. The expert drives on that decision (plus DART), so the visited states are
the expert's; the context columns (x, y, yaw, speed) are the true ones. Under a latency replay the
expert's actions take effect after a replayed latency, so the data includes the drift that latency causes.

``--driver BUNDLE --beta B`` collects from a policy's own states (DAgger's data): each control step the
executed action is the expert's with probability B (its decision plus DART), else the bundle's, decided on
the observation, drawn from a generator seeded per episode. Whoever drives, the stored image is the
observation of that step, the very image the bundle was (or would have been) given, and the stored label is
the expert's decision on the true state, as above. Two extra columns say per frame who drove (``driver``:
expert or policy) and what the bundle chose (``policy_action``). Every action, the expert's too, takes effect
after the bundle's median measured latency (as in edge-run, measured once at the start and recorded in
meta.json), or after ``--latency-ms``, or after a latency replayed from ``--latency-from``.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edgebc.runtime.actions import ACTIONS, Action
from edgebc.runtime.cli import ArgumentParser, float_in, int_in, progress, run_cli
from edgebc.runtime.dataset import OUTPUT as DATASET_OUTPUT
from edgebc.runtime.dataset import DatasetWriter
from edgebc.runtime.imagespec import TRACK_MOTIONS, VIEWS, ImageSpec
from edgebc.runtime.limits import MAX_FRAMES, check_count, seed_list
from edgebc.runtime.options import TRUST
from edgebc.runtime.outputs import check_output_dir
from edgebc.runtime.tables import markdown_table

from .drivers.yielding import EXPERT_SEES
from .errors import SimError
from .options import ACTORS, BACKEND, LATENCY, PERTURBATION_FILES, PERTURBATIONS
from .perturb import LatencyReplay, add_yield_arguments, load_dynamics, load_latency_replay, load_noise, load_perception
from .pool import Backend, run_tasks
from .world.actors import TrafficDensity
from .world.layout import TownLayout
from .world.localization import map_match_config
from .world.planner import plan_route
from .world.scenarios import get_scenario, parse_scenarios
from .world.town import CONTROL_PRESETS, HELD_OUT_TOWN_SEEDS_FROM, SCALES, ControlMix, generate_town

VERSION = 1
#: With the perceived yield cue, the kind of stop behind each frame's label (light, stop_sign, actor, or empty):
#: a ``stop`` label for an ``actor`` has no disc in its image, so it is no function of the image alone.
LABEL_STOP_COLUMN = "label_stop"
#: Per-frame columns a --driver collection adds: who drove that step, and what the bundle chose.
DRIVER_COLUMNS = ("driver", "policy_action")
#: Image sides edge-collect renders: 8 is ImageSpec's minimum; 512 keeps a 20k-frame dataset near 5 GB in memory.
SIZE_RANGE = int_in(8, 512)
#: Identical consecutive frames kept (a red light); at least one, or no frame is ever kept and collection never ends.
MAX_REPEATS_RANGE = int_in(1, 1000)


@dataclass
class Episode:
    """One driven route: frames (image, expert label, context) and how it ended."""

    pair: int
    direction: int  # 0: A->B, 1: B->A
    town_seed: int
    images: list[np.ndarray] = field(default_factory=list)
    labels: list[int] = field(default_factory=list)
    context: list[dict] = field(default_factory=list)
    termination: str | None = None
    events: list[dict] = field(default_factory=list)
    route_length_m: float = 0.0


# ---- worker side ---------------------------------------------------------------------------
@dataclass
class _CollectWorker:
    """A worker's state: the collection settings and the envs it built, one per town seed."""

    cfg: dict
    envs: dict = field(default_factory=dict)
    policy: object = None  # the --driver bundle, loaded once per worker

    def env_for(self, town_seed: int, scenario: str | None = None):
        from .env import DrivingEnv

        if (town_seed, scenario) not in self.envs:
            cfg = self.cfg
            layout = TownLayout.from_dict(cfg["layout"]) if cfg.get("layout") else generate_town(
                town_seed, cfg["scale"], obstacles=cfg["obstacles"], controls=cfg["controls"])
            self.envs[(town_seed, scenario)] = DrivingEnv(
                layout, town_seed=town_seed, image_spec=ImageSpec.from_dict(cfg["image_spec"]),
                action_latency_s=cfg["latency_ms"] / 1000.0, traffic=cfg.get("traffic"), scenario=scenario,
                perception=_perception_spec(cfg), **_perturbation_kwargs(cfg))
        return self.envs[(town_seed, scenario)]

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()


def _init_worker(cfg: dict, files=None) -> _CollectWorker:
    worker = _CollectWorker(cfg)
    if cfg.get("driver"):
        files = files or {}
        keys = cfg["trusted_keys"]
        worker.policy = _load_driver(files.get("driver", cfg["driver"]),
                                     [files.get(k, k) for k in keys] if keys is not None else None, cfg["allow_native"])
    return worker


def _load_driver(bundle: str, trusted_keys, allow_native: bool):
    """The --driver bundle through the runtime (one thread: the workers are the parallelism)."""
    from edgebc.runtime import load

    return load(bundle, threads=1, trusted_keys=trusted_keys, allow_native=allow_native)


def _pair_task(worker, pair: int) -> list[Episode]:
    return drive_pair(worker.state, pair)


def _perception_spec(cfg: dict):
    from .world.perception import PerceptionSpec

    return PerceptionSpec(**cfg["perception_model"]) if cfg.get("perception_model") else None


def _perturbation_kwargs(cfg: dict) -> dict:
    import msgspec

    from .world.dynamics import DynamicsSpec
    from .world.localization import LocalizationSpec

    kw = {}
    if cfg.get("noise_model"):
        kw["localization"] = msgspec.convert(cfg["noise_model"], LocalizationSpec)
    if cfg.get("dynamics_model"):
        kw["dynamics"] = msgspec.convert(cfg["dynamics_model"], DynamicsSpec)
    return kw


def drive_pair(state: _CollectWorker, pair: int) -> list[Episode]:
    """Drive route pair ``pair`` (A->B then B->A) with the expert; deterministic in (seed, town, pair)."""
    cfg = state.cfg
    town_seed = cfg["town_seeds"][pair % len(cfg["town_seeds"])]
    names = cfg.get("scenarios") or [None]
    env = state.env_for(town_seed, names[pair % len(names)])
    rng = np.random.default_rng(np.random.SeedSequence([cfg["seed"], town_seed, pair]))
    a, b = env.sample_endpoints(rng)
    for _ in range(20 if env.scenario_name else 0):  # a route pair on which the pair's scenario has a place
        if get_scenario(env.scenario_name).applies(env, plan_route(env.net, a, b)):
            break
        a, b = env.sample_endpoints(rng)
    out = []
    for direction, (start, goal) in enumerate(((a, b), (b, a))):
        ep = Episode(pair, direction, town_seed)
        dart = np.random.default_rng(np.random.SeedSequence([cfg["seed"], town_seed, pair, direction, 0xDA27]))
        mixer = np.random.default_rng(np.random.SeedSequence([cfg["seed"], town_seed, pair, direction, 0xBE7A]))
        ep_seed = int(rng.integers(2**31))
        obs, info = env.reset(seed=ep_seed, options={"route": (start, goal)})
        ep.route_length_m = info["route_length_m"]
        replay = LatencyReplay.from_dict(cfg["latency_replay"]) if cfg.get("latency_replay") else None
        replay_rng = replay.rng(ep_seed) if replay is not None else None
        repeats = 0
        triggered_t = None
        for step in range(100_000):
            if cfg.get("expert_sees", "truth") != "truth":  # the rule on what the scooter perceives: a function of it
                label, stop = env.perceived_decision(cfg["expert_sees"] == "tracks-held")
                stop_kind = stop.kind if stop is not None else None
            else:
                label, stop_kind = info["expert_action"], info["stop"]
            extra = {}
            if state.policy is not None:
                # the bundle decides on the observation every step (its agreement is measured), but drives
                # only where the mixture says so; the draw is made every step so it never depends on the policy
                policy_action = state.policy.act(obs).action_id
                expert_drives = mixer.uniform() < cfg["beta"]
                extra = {"driver": "expert" if expert_drives else "policy", "policy_action": ACTIONS[policy_action]}
            if cfg.get("label_stop"):
                extra[LABEL_STOP_COLUMN] = stop_kind or ""
            if ep.images and label == ep.labels[-1] and np.array_equal(obs, ep.images[-1]):
                repeats += 1  # idle frames (waiting at a red light) add nothing new past a few
            else:
                repeats = 0
            if repeats < cfg["max_repeats"]:
                ep.images.append(obs)
                ep.labels.append(label)
                ep.context.append({"step": step, "t": info["t"], "x": info["x"], "y": info["y"],
                                   "yaw": info["yaw"], "speed": info["speed"], **extra})
            action = label
            if cfg["dart_prob"] > 0 and label != Action.STOP and dart.uniform() < cfg["dart_prob"]:
                # perturb the steering only: a random stop teaches nothing about recovering from drift
                action = int(dart.choice([a_ for a_ in (Action.FORWARD, Action.LEFT, Action.RIGHT) if a_ != label]))
            if extra.get("driver") == "policy":
                action = policy_action
            if replay is not None:
                env.action_latency_s = replay.draw_ms(replay_rng) / 1000.0
            obs, _, term, trunc, info = env.step(action)
            ep.events += info["events"]
            if term or trunc:
                break
            if cfg.get("encounter_s") is not None:
                if triggered_t is None and info.get("scenario_status") == "triggered":
                    triggered_t = info["t"]
                if triggered_t is not None and info["t"] - triggered_t >= cfg["encounter_s"]:
                    info["termination"] = "encounter over"  # the rest of the route is plain driving
                    break
            if len(ep.images) >= cfg["max_frames"]:
                info["termination"] = "frame budget"  # no episode is kept beyond --frames anyway
                break
        ep.termination = info["termination"]
        out.append(ep)
    return out


# ---- driver side ---------------------------------------------------------------------------
def _pairs(cfg: dict, backend: Backend, files: dict | None = None):
    """Yield route-pair results in pair order, ``workers + 1`` pairs in flight (little wasted work at the end)."""
    window = backend.workers + 1 if backend.kind == "process" else None
    for outcome in run_tasks(_pair_task, itertools.count(), backend, init=_init_worker, init_arg=cfg, window=window,
                             files=files):
        yield outcome.value


def parse_town_seeds(text: str) -> list[int]:
    """'5' -> [5]; '0-9' -> [0..9]; '1,4,7' -> [1, 4, 7]; bounded (runtime.limits) before the list is built."""
    return seed_list(text, "--town-seed", error=SimError)


def collect(
    out: str,
    *,
    frames: int | None = None,
    routes: int | None = None,
    town_seeds=(0,),
    scale: str = "small",
    layout: TownLayout | None = None,
    view: str | None = None,
    size: int | None = None,
    dart_prob: float = 0.0,
    workers: int = 1,
    seed: int = 0,
    obstacles: int = 2,
    max_repeats: int = 3,
    show_progress: bool = True,
    backend: str = "process",
    ray_address: str | None = None,
    noise: str | None = None,
    localizer: str | None = None,
    dynamics: str | None = None,
    latency_from: str | None = None,
    controls: "ControlMix | str | None" = None,
    scenario: str | None = None,
    traffic: "TrafficDensity | str | float | None" = None,
    draw_actors: bool = False,
    yield_cue: str | None = None,
    tracks: bool | None = None,
    track_motion: str | None = None,
    perception: str | None = None,
    encounter_s: float | None = None,
    expert_sees: str = "truth",
    driver: str | None = None,
    beta: float = 1.0,
    latency_ms: float | None = None,
    trusted_keys=None,
    allow_native: bool = False,
    force: bool = False,
    inputs=(),
) -> dict:
    """Collect a dataset into ``out``; returns its meta (class counts, episodes, timings). ``noise``,
    ``dynamics`` (preset names or files) and ``latency_from`` (a profile.json) perturb every episode.

    ``driver`` (a bundle folder) drives instead of the expert on a share ``1 - beta`` of the steps; the
    images are then the bundle's own spec (``size``/``view`` default to it and must agree with it), and every
    action takes effect after ``latency_ms`` (default: the bundle's median measured latency; 0 without one).

    ``expert_sees="tracks"`` labels (and drives) with the expert's rule on the perceived tracks instead of the
    true actors: every label is then a function of what the scooter perceived, the tracks the image shows.

    ``encounter_s`` ends an episode that many seconds after its scenario starts (a dataset dense in encounters:
    a route is ~100 s with one encounter in it); episodes without one run to their end.

    ``out`` is replaced only if it is empty or an earlier dataset (``force``: any folder), and never when it is,
    holds or lies in an input: the perturbation files, the driver bundle, the trusted keys or one of ``inputs``."""
    files = [f for f in (noise, dynamics, latency_from, perception)
             if f and Path(f).suffix.lower() in PERTURBATION_FILES]
    check_output_dir(out, DATASET_OUTPUT, inputs=[*files, driver, *(trusted_keys or []), *inputs], force=force)
    if (frames is None) == (routes is None):
        raise SimError("give exactly one of --frames N or --routes N")
    if frames is not None:
        check_count(frames, "--frames", MAX_FRAMES, error=SimError)
    if routes is not None:
        check_count(routes, "--routes", MAX_FRAMES, error=SimError)
    for flag, value, rng in (("--size", size, SIZE_RANGE), ("--max-repeats", max_repeats, MAX_REPEATS_RANGE)):
        if value is not None and (problem := rng.check(value)):
            raise SimError(f"{flag}: {problem}")
    if not 0.0 <= dart_prob <= 1.0:
        raise SimError(f"--dart-prob must be within 0..1, got {dart_prob}")
    if encounter_s is not None and not (scenario and 0.0 < encounter_s <= 600.0):
        raise SimError(f"--encounter-s needs --scenario and a number of seconds in (0, 600], got {encounter_s}")
    if expert_sees not in EXPERT_SEES:
        raise SimError(f"--expert-sees must be one of {', '.join(EXPERT_SEES)}, got {expert_sees!r}")
    if not 0.0 <= beta <= 1.0:
        raise SimError(f"--beta must be within 0..1, got {beta}")
    if beta != 1.0 and driver is None:
        raise SimError("--beta mixes the expert with a --driver BUNDLE: give the bundle too")
    if latency_ms is not None and not (0.0 <= latency_ms <= 10_000 and np.isfinite(latency_ms)):
        raise SimError(f"--latency-ms must be within 0..10000, got {latency_ms}")
    if latency_ms is not None and latency_from:
        raise SimError("choose one of --latency-ms and --latency-from")
    if scale not in SCALES:
        raise SimError(f"unknown --town-scale {scale!r} (expected one of {', '.join(SCALES)})")
    policy = _load_driver(driver, trusted_keys, allow_native) if driver is not None else None
    actors_present = bool(scenario) or not TrafficDensity.parse(traffic).empty
    cue = yield_cue or ("perceived" if actors_present else "oracle")
    draw_tracks = (cue == "perceived" and not draw_actors) if tracks is None else tracks
    if track_motion is not None and not draw_tracks:
        raise SimError("--track-motion is what the perceived-tracks layer's trail shows: the images have no such layer")
    try:
        spec = ImageSpec(size or 64, size or 64, view or "camera", actors=draw_actors, tracks=draw_tracks,
                         yield_cue=cue, track_motion=track_motion or "absolute")
    except ValueError as e:
        raise SimError(f"bad image settings: {e}") from None
    if policy is not None:
        own = policy.spec
        if (size is not None and (size, size) != own.shape) or (view is not None and view != own.view):
            raise SimError(
                f"--driver {driver} sees {own.height}x{own.width} {own.view} images; drop --size/--view or give "
                f"--size {own.height} --view {own.view}"
            )
        spec = own if yield_cue is None else dataclasses.replace(own, yield_cue=yield_cue)
    if workers < 1:
        raise SimError(f"--workers must be >= 1, got {workers}")
    if latency_ms is not None:
        latency_source = "fixed (--latency-ms)"
    elif latency_from:
        latency_ms, latency_source = 0.0, "replayed per step from --latency-from"
    elif policy is not None:
        latency_ms, latency_source = round(policy.median_act_ms(), 1), "the driver's median measured at startup"
    else:
        latency_ms, latency_source = 0.0, "none"
    noise_spec, noise_name = load_noise(noise, localizer)
    dyn_spec, dyn_name = load_dynamics(dynamics)
    replay = load_latency_replay(latency_from) if latency_from else None
    perc_spec, perc_name = load_perception(perception, spec.yield_cue == "perceived" or spec.tracks)
    if expert_sees != "truth" and (perc_spec is None or not actors_present):
        raise SimError("--expert-sees tracks needs actors (--scenario/--traffic) and a perception model (the "
                       "perceived yield cue, the default with actors)")
    town_seeds = list(town_seeds)
    if layout is not None:
        # one rule with edge-run: --town-seed seeds the routes; a layout's params.seed is provenance only
        town_seeds = town_seeds[:1]
    mix = ControlMix() if controls is None else ControlMix.parse(controls)
    scenarios = parse_scenarios(scenario) if scenario else []  # route pair k drives scenario k mod len
    density = TrafficDensity.parse(traffic)
    cfg = {
        "scenarios": scenarios,
        "traffic": None if density.empty else density.to_dict(),
        "layout": layout.to_dict() if layout is not None else None,
        "scale": scale,
        "obstacles": obstacles,
        "controls": mix.to_dict(),
        "town_seeds": town_seeds,
        "image_spec": spec.to_dict(),
        "seed": seed,
        "dart_prob": dart_prob,
        "max_repeats": max_repeats,
        "max_frames": frames if frames is not None else 10**9,
        "noise_model": noise_spec.to_dict() if noise_spec is not None else {},
        "dynamics_model": dyn_spec.to_dict() if dyn_spec is not None else {},
        "latency_replay": replay.to_dict() if replay is not None else {},
        "latency_ms": float(latency_ms),
        "perception_model": perc_spec.to_dict() if perc_spec is not None else {},
        "label_stop": spec.yield_cue == "perceived",
        "encounter_s": encounter_s,
        "expert_sees": expert_sees,
        "driver": str(Path(driver).resolve()) if driver is not None else None,
        "beta": float(beta),
        "trusted_keys": [str(Path(k).resolve()) for k in trusted_keys] if trusted_keys is not None else None,
        "allow_native": bool(allow_native),
    }
    towns = [
        layout.params if layout is not None else generate_town(s, scale, obstacles=obstacles, controls=mix).params
        for s in town_seeds
    ]
    meta = {
        "source": "edge-collect",
        "collect_version": VERSION,
        "image_spec": spec.to_dict(),
        "seed": seed,
        "controls": mix.to_dict(),
        "town_seeds": town_seeds,
        "towns": towns,
        "dart_prob": dart_prob,
        "max_repeats": max_repeats,
        "expert": _expert_params(),
        **({"scenarios": scenarios} if scenarios else {}),
        **({"encounter_s": encounter_s} if encounter_s is not None else {}),
        **({"traffic": density.to_dict()} if not density.empty else {}),
        **({"perception": {"name": perc_name, "model": perc_spec.to_dict()}} if perc_spec is not None else {}),
        **({"labels": "the expert's decision on the true state; with the perceived yield cue a stop for an actor "
            f"(column {LABEL_STOP_COLUMN} = actor) has no disc in its image: that label is no function of the "
            "image alone"} if spec.yield_cue == "perceived" and expert_sees == "truth" else {}),
        **({"expert_sees": expert_sees,
            "labels": "the expert's rule on the perceived tracks (what the scooter's perception reported), which "
            "also drove: a stop for an actor is for a track, the one the tracks layer draws"}
           if expert_sees != "truth" else {}),
    }
    if noise_spec is not None or dyn_spec is not None or replay is not None:
        meta["perturbations"] = {
            "noise": noise_name,
            "noise_model": cfg["noise_model"],
            "dynamics": dyn_name,
            "dynamics_model": cfg["dynamics_model"],
            "latency_replay": replay.summary() if replay is not None else {},
            "image": "drawn from the estimated pose (what a policy sees on the road)",
            "label": "the expert's decision on the true state",
        }
        if noise_spec is not None and noise_spec.map_matched:  # the filter that drew the images: what ships with
            meta["perturbations"]["localizer"] = {  # a bundle trained on them (its manifest's localizer section)
                "method": noise_spec.localizer, "noise": noise_name,
                "config": map_match_config(noise_spec).to_dict()}
    if latency_ms or policy is not None:
        meta["latency_ms"] = float(latency_ms)
        meta["latency_source"] = latency_source
    if policy is not None:
        meta["driver"] = {
            "bundle": cfg["driver"],
            "name": policy.name,
            "beta": float(beta),
            "mixing": "per control step: the expert's action (with DART) with probability beta, else the bundle's",
            "image": "the observation the bundle was given that step",
            "label": "the expert's decision on the true state",
            "provenance": policy.provenance(),
        }
    t0 = time.perf_counter()
    total = frames if frames is not None else routes
    episodes = Counter()
    events = Counter()
    n_frames = n_eps = 0
    drove = Counter()
    agree = 0
    extra_columns = (DRIVER_COLUMNS if policy is not None else ()) + ((LABEL_STOP_COLUMN,) if cfg["label_stop"] else ())
    files = {"driver": cfg["driver"]} if policy is not None else {}
    files |= {k: k for k in cfg["trusted_keys"] or () if policy is not None and Path(k).is_file()}
    del policy  # the workers load their own copy
    with DatasetWriter(out, meta=meta, extra_columns=extra_columns) as w:
        bar = progress(
            total=total, desc="collect", unit="frame" if frames else "route", disable=None if show_progress else True
        )
        pairs = _pairs(cfg, Backend(backend, workers, ray_address), files)
        try:
            for pair_eps in pairs:
                for ep in pair_eps:
                    keep = len(ep.images) if frames is None else min(len(ep.images), frames - n_frames)
                    for i in range(keep):
                        if "driver" in ep.context[i]:
                            drove[ep.context[i]["driver"]] += 1
                            agree += ep.context[i]["policy_action"] == ACTIONS[ep.labels[i]]
                        w.add(
                            ep.images[i],
                            ep.labels[i],
                            episode=n_eps,
                            route=2 * ep.pair + ep.direction,
                            town_seed=ep.town_seed,
                            **ep.context[i],
                        )
                    n_frames += keep
                    episodes[ep.termination] += 1
                    for e in ep.events:
                        events[e["kind"] if e["kind"] != "collision" else f"collision:{e['with']}"] += 1
                    n_eps += 1
                    bar.update(keep if frames is not None else 1)
                    if (frames is not None and n_frames >= frames) or (routes is not None and n_eps >= routes):
                        break
                else:
                    continue
                break
        finally:
            pairs.close()  # stops the worker pool
            bar.close()
        w.meta.update(
            {
                "episodes": n_eps,
                "terminations": dict(episodes),
                "infractions": dict(events),
                "wall_s": round(time.perf_counter() - t0, 2),
                "workers": workers,
            }
        )
        if "driver" in w.meta:
            w.meta["driver"] |= {
                "frames_by_driver": {k: drove[k] for k in ("expert", "policy")},
                "policy_share": round(drove["policy"] / max(n_frames, 1), 4),
                "policy_agreement": round(agree / max(n_frames, 1), 4),
            }
        counts = dict(zip(ACTIONS, w.counts))
    return {**w.meta, "frames": n_frames, "class_counts": counts}


def _expert_params() -> dict:
    from . import env
    from .drivers import expert

    return {
        "heading_threshold_deg": expert.HEADING_THRESHOLD_DEG,
        "lookahead_index": expert.LOOKAHEAD_INDEX,
        "stop_margin_m": env.STOP_MARGIN_M,  # a stop shows from the braking distance + one period + this on
        "scooter": "rider",  # edge-collect drives the default scooter (world.scooter.SCOOTER_PRESETS)
    }


def balance_table(counts: dict[str, int]) -> str:
    n = max(1, sum(counts.values()))
    rows = [(a, c, f"{100 * c / n:.1f} %") for a, c in counts.items()]
    return markdown_table(("action", "frames", "share"), rows, align="lrr")


def build_parser() -> ArgumentParser:
    none = argparse.SUPPRESS  # no "(default: None)" in --help for options without a default
    ap = ArgumentParser(
        prog="edge-collect",
        description="Drive the expert over routes and write a behavior-cloning "
        "dataset (images/, labels.csv, meta.json).",
    )
    ap.add_argument(
        "--out",
        required=True,
        default=none,
        help="dataset folder to write; an existing one is replaced only if it is a dataset or empty",
    )
    ap.add_argument("--force", action="store_true", help="replace an --out folder that is not a dataset")
    g = ap.add_mutually_exclusive_group()
    g.add_argument(
        "--frames", type=int_in(1), default=none, help="number of labelled frames (2000 unless --routes is given)"
    )
    g.add_argument(
        "--routes", type=int_in(1), default=none, help="number of routes (episodes) to drive, in A->B/B->A pairs"
    )
    ap.add_argument(
        "--town-seed", default="0", help="town seed, range (0-9) or list (1,4,7); 0..999 are for collection"
    )
    ap.add_argument(
        "--town-scale", default="small", choices=sorted(SCALES), help="small: ~200x200 m; town01: ~450x385 m"
    )
    ap.add_argument(
        "--layout",
        default=none,
        help="town layout JSON to drive in instead of a generated town (--town-seed then seeds its routes)",
    )
    ap.add_argument(
        "--controls",
        default="default",
        metavar="MIX",
        help=f"share of generated junctions with lights / two-way stops / all-way stops: a preset "
        f"({', '.join(CONTROL_PRESETS)}) or lights=0.4,stop=0.2,all_way=0.3",
    )
    ap.add_argument("--obstacles", type=int_in(0, 100), default=2, help="parked obstacles per generated town")
    ap.add_argument("--view", default=None, choices=VIEWS,
                    help="path image view (default: the --driver's, else camera)")
    ap.add_argument("--size", type=SIZE_RANGE, default=None,
                    help="image width and height in pixels (default: the --driver's, else 64)")
    ap.add_argument(
        "--dart-prob", type=float_in(0, 1), default=0.0, help="probability that a step's steering is perturbed"
    )
    BACKEND.add_to(ap, workers_default=os.cpu_count() or 1, help={"--workers": "worker processes"})
    ap.add_argument("--seed", type=int_in(0, 2**32 - 1), default=0, help="route and noise seed")
    ap.add_argument(
        "--max-repeats", type=MAX_REPEATS_RANGE, default=3, help="keep at most this many identical consecutive frames"
    )
    ap.add_argument("--encounter-s", type=float_in(0, 600), metavar="S", default=none,
                    help="with --scenario: end each episode S seconds after its scenario starts, so the frames hold "
                    "many encounters instead of one per ~100 s route (episodes without one run to their end)")
    PERTURBATIONS.add_to(ap, title="perturbations (as in edge-run; the label stays the expert's on the true state)",
                         help={"--noise": "localization error of the pose the stored image is drawn from (the presets "
                               "of edge-run --noise, or a TOML/JSON file; default: none)"})
    LATENCY.add_to(ap, help={
        "--latency-from": "delay the expert's actions by latencies replayed from an edge-profile report",
        "--latency-ms": "fixed delay (ms) before every action takes effect (default: the --driver's median measured "
        "latency, else 0)"})
    g = ap.add_argument_group("a policy's own states (DAgger): the stored label stays the expert's")
    g.add_argument("--driver", metavar="BUNDLE", default=none,
                   help="a bundle (edge-export) that drives on a share 1 - BETA of the steps, seeing the stored image")
    g.add_argument("--beta", type=float_in(0, 1), default=1.0,
                   help="probability that a step's executed action is the expert's (needs --driver below 1)")
    TRUST.add_to(ap)
    g = ACTORS.add_to(ap, help={
        "--scenario": "route pairs drive these scenarios in turn ('all': every one; see --list-scenarios)",
        "--traffic": "background walkers and cars per km: a preset (none, light, busy), a number, or walkers=W,cars=C"})
    g.add_argument("--draw-actors", action="store_true",
                   help="also draw actors' true footprints (pixel value 64) into the images (recorded in the image "
                   "spec)")
    add_yield_arguments(g)
    g.add_argument("--expert-sees", choices=EXPERT_SEES, default="truth",
                   help="the expert that labels and drives yields from the true actors (default: the privileged "
                   "teacher) or from the perceived tracks (labels that are a function of what the scooter perceives); "
                   "tracks-held also holds a yield for 1 s past its last conflict while faster than a creep")
    g.add_argument("--no-tracks", dest="tracks", action="store_false", default=None,
                   help="with --yield-cue perceived, leave the perceived-tracks layer out of the images (a policy "
                   "blind to actors: the ablation)")
    g.add_argument("--track-motion", choices=TRACK_MOTIONS, default=None,
                   help="what the tracks' trail shows: where each goes over the ground (absolute, the default) or "
                   "relative to the scooter running straight on at its own speed (relative: how fast it closes)")
    return ap


def _main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    args.frames, args.routes, args.layout = (getattr(args, k, None) for k in ("frames", "routes", "layout"))
    perturbations, latency, trust = PERTURBATIONS.from_args(args), LATENCY.from_args(args), TRUST.from_args(args)
    perturb = {"noise": perturbations.noise, "localizer": perturbations.localizer, "dynamics": perturbations.dynamics,
               "latency_from": latency.latency_from}
    driver = getattr(args, "driver", None)
    seeds = parse_town_seeds(args.town_seed)
    layout = TownLayout.load(args.layout) if args.layout else None
    if layout is None and max(seeds) >= HELD_OUT_TOWN_SEEDS_FROM:
        print(
            f"edge-collect: warning: town seeds >= {HELD_OUT_TOWN_SEEDS_FROM} are reserved for evaluation",
            file=sys.stderr,
        )
    frames = args.frames if args.frames is not None or args.routes is not None else 2000
    meta = collect(
        args.out,
        frames=frames,
        routes=args.routes,
        town_seeds=seeds,
        scale=args.town_scale,
        layout=layout,
        view=args.view,
        size=args.size,
        dart_prob=args.dart_prob,
        workers=args.workers,
        backend=BACKEND.from_args(args).kind,
        ray_address=args.ray_address,
        seed=args.seed,
        obstacles=args.obstacles,
        max_repeats=args.max_repeats,
        controls=args.controls,
        scenario=args.scenario,
        traffic=args.traffic,
        draw_actors=args.draw_actors,
        yield_cue=args.yield_cue,
        tracks=args.tracks,
        track_motion=args.track_motion,
        perception=args.perception,
        encounter_s=getattr(args, "encounter_s", None),
        expert_sees=args.expert_sees,
        driver=driver,
        beta=args.beta,
        latency_ms=latency.latency_ms,
        **trust.load_kwargs(),
        **perturb,
        force=args.force,
        inputs=[args.layout],  # collect() refuses a bad --out before any work
    )
    print(f"wrote {meta['frames']} frames from {meta['episodes']} routes to {args.out} in {meta['wall_s']} s")
    print(balance_table(meta["class_counts"]))
    ends = ", ".join(f"{k}: {v}" for k, v in sorted(meta["terminations"].items(), key=lambda kv: str(kv[0])))
    print(f"route endings: {ends}; infractions/collisions: {meta['infractions'] or 'none'}")
    if "driver" in meta:
        d = meta["driver"]
        print(f"driven by the policy on {100 * d['policy_share']:.1f} % of the frames (beta {d['beta']:g}); "
              f"it agreed with the expert's label on {100 * d['policy_agreement']:.1f} %")
    return 0


def main(argv=None) -> int:
    return run_cli("edge-collect", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
