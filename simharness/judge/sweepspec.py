"""The ``edge-sweep`` file: which policies, which routes, which axes to vary; validated by one typed schema.

A sweep file (TOML)::

    name = "latency-vs-rate"            # optional: names the default output folder
    policies = ["expert", "runs/edgecnn/bundle"]   # "expert" or bundle folders (relative to this file)
    seeds = 3                           # replicates (0, 1, 2) or a list; the 95 % CI is over these

    [suite]                             # either a saved suite (routes pinned) ...
    # file = "suite.json"
    town_seeds = "1000-1003"            # ... or generated towns (a list or a range), pooled in each row,
    routes_per_town = 2                 #     this many routes in each, per seed replicate
    # town_file = "layout.json"         #     or routes in one layout file
    # controls = "eval"                 # junction control mix of generated towns (edge-run's --controls)

    [axes]                              # every combination is one row of the results
    latency_ms = [0, 100, 200]
    control_hz = [10, 5]
    # latency = [0, "measured", "jetson-nano"]  # ms, the bundle's median measured latency, or a profile's budget
    # profile = ["jetson-nano", "raspberry-pi-5"]  # a device profile's latency budget and control rate
    # noise = ["none", "consumer"]      # localization presets or files; localizer = ["raw", "fused", "map-matched"]
    # dynamics = ["nominal", "wet"]     # vehicle dynamics presets or files
    # town_seed = [1000, 1001]          # one row per town instead of pooling them
    # town_scale = ["small", "town01"]

    [run]
    max_time_s = 90                     # optional episode time limit
    threads = 1                         # onnxruntime threads per episode

Axes plug in by registration: ``register_axis(Axis(...))`` adds a typed key under ``[axes]`` and says how a
value changes an episode (its suite, its ``RunConfig`` fields, or extra ``DrivingEnv`` arguments). Axes that
arrive later (scenario, traffic density, ...) are one registration each. An axis may also check and normalise
its values when the file is read (``prepare``: a preset name checked, a file path resolved against the file).

``Sweep.run`` holds the fixed settings of every episode: any ``RunConfig`` field (``edge-run --sweep`` puts
all of its own options there, so a flag edge-run gains works in sweeps too); axes change them per combination.

A seed replicate is a fresh draw of everything random in an episode. With generated towns that includes
its routes: replicate ``s`` drives route indices ``s*R .. s*R+R-1`` of every town (``R`` routes per town).
With a suite file the routes stay pinned and only the episode's reset seed changes (replicate 0 keeps the
suite's own seed); the world has no other randomness today, so such replicates repeat each other.
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, Callable, Iterator, Literal

import msgspec

from edgebc.runtime import versioned
from edgebc.runtime.errors import EdgeBCError
from edgebc.runtime.limits import (
    MAX_AXIS_VALUES,
    MAX_EPISODES,
    MAX_ROUTES_PER_TOWN,
    MAX_SEED,
    MAX_SEEDS,
    MAX_TOWN_SEEDS,
    seed_list,
)
from edgebc.runtime.versioned import describe_validation_error

from ..errors import SimError
from ..world.town import SCALES, ControlMix
from .runconfig import RunConfig
from .suite import DEFAULT_EVAL_CONTROLS, HELD_OUT_TOWN_SEEDS_FROM, RouteCase, Suite, SuiteError, episode_seed


class SweepError(EdgeBCError):
    """A sweep file is missing or invalid, or its output folder cannot be used; the message names the key."""


# ---- the episode a combination of axis values makes ------------------------------------------


@dataclass
class EpisodePlan:
    """What the axes decide for one combination, before its routes are drawn.

    ``suite``: how routes are drawn (town seeds, scale, ...); ``run``: ``RunConfig`` fields;
    ``env``: extra ``DrivingEnv`` keyword arguments.
    """

    suite: dict[str, Any] = field(default_factory=dict)
    run: dict[str, Any] = field(default_factory=dict)
    env: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Axis:
    """One dimension a sweep can vary: its key under ``[axes]``, the type of a value, and how a value applies."""

    name: str
    type: Any
    apply: Callable[[EpisodePlan, Any], None]
    help: str = ""
    suite_level: bool = False  # it changes which routes are drawn (so it cannot vary a pinned suite file)
    #: ``prepare(value, base) -> value``: checks a value when the sweep is read (a bad one raises an EdgeBCError)
    #: and may normalise it (a file resolved against ``base``, the sweep file's folder).
    prepare: Callable[[Any, Path], Any] | None = None


AXES: dict[str, Axis] = {}


def register_axis(axis: Axis) -> Axis:
    """Add ``axis`` to the sweep schema (a later registration under the same name replaces it)."""
    AXES[axis.name] = axis
    return axis


def _set(section: str, key: str) -> Callable[[EpisodePlan, Any], None]:
    def apply(plan: EpisodePlan, value) -> None:
        getattr(plan, section)[key] = value

    return apply


#: An in-loop latency, ms: edge-run --latency-ms's range (a number, never inf or NaN).
LatencyMs = Annotated[float, msgspec.Meta(ge=0.0, le=10_000.0)]

register_axis(Axis("latency_ms", LatencyMs, _set("run", "latency_ms"),
                   "fixed in-loop latency per action, ms"))
register_axis(Axis("control_hz", Annotated[float, msgspec.Meta(gt=0.0, le=120.0)], _set("run", "control_hz"),
                   "control rate, Hz"))
register_axis(Axis("town_seed", Annotated[int, msgspec.Meta(ge=0, le=MAX_SEED)],
                   lambda p, v: p.suite.update(town_seeds=[v]),
                   "generated town seed (one row per town)", suite_level=True))
register_axis(Axis("town_scale", Literal[tuple(sorted(SCALES))], _set("suite", "town_scale"),
                   "town generator scale", suite_level=True))

#: A ``latency`` value resolved per policy when the sweep expands: the bundle's median measured act() latency
#: (the expert's is 0), measured once and kept in the output folder so a resumed sweep keys episodes alike.
MEASURED = "measured"


def _profile(name: str):
    from edgebc.runtime.device import load_profile

    return load_profile(name)


def _prepare_latency(value, base: Path):
    if isinstance(value, str) and value != MEASURED:
        try:
            float(value)
        except ValueError:
            _profile(value)  # an unknown profile is one line naming the packaged ones
        else:
            raise SweepError(f"a latency is a number of ms >= 0, {MEASURED!r} or a device profile name")
    return value


def _apply_latency(plan: EpisodePlan, value) -> None:
    if isinstance(value, str) and value != MEASURED:
        value = _profile(value).budget.latency_p99_ms
    plan.run["latency_ms"] = value


def _prepare_profile(value: str, base: Path) -> str:
    _profile(value)
    return value


def _apply_profile(plan: EpisodePlan, name: str) -> None:
    # as edge-run --profile: the budget's p99 latency in the loop, at the profile's control rate (its thread
    # count only changes speed, not results, so the sweep's own threads stay)
    budget = _profile(name).budget
    plan.run |= {"latency_ms": budget.latency_p99_ms, "control_hz": budget.control_rate_hz}


def _perturbation_file(value: str, base: Path) -> str:
    path = Path(value)
    if path.suffix.lower() in (".toml", ".json") and not path.is_absolute() and (base / path).is_file():
        return str((base / path).resolve())
    return value


def _prepare_noise(value: str, base: Path) -> str:
    from ..perturb import load_noise

    value = _perturbation_file(value, base)
    load_noise(value)
    return value


def _apply_noise(plan: EpisodePlan, value: str) -> None:
    from ..perturb import load_noise

    fixed = plan.run.get("noise_model") or {}  # the fixed --localizer holds, and the matcher's own settings
    spec, label = load_noise(value, fixed.get("localizer"))
    if fixed.get("map_match"):
        spec = dataclasses.replace(spec, map_match=fixed["map_match"])
    plan.run |= {"noise": label, "noise_model": spec.to_dict()}


def _apply_localizer(plan: EpisodePlan, value: str) -> None:
    from ..perturb import load_noise

    if plan.run.get("noise_model"):
        plan.run["noise_model"] = plan.run["noise_model"] | {"localizer": value}
    else:
        spec, label = load_noise(None, value)
        plan.run |= {"noise": label, "noise_model": spec.to_dict()}


def _prepare_dynamics(value: str, base: Path) -> str:
    from ..perturb import load_dynamics

    value = _perturbation_file(value, base)
    load_dynamics(value)
    return value


def _apply_dynamics(plan: EpisodePlan, value: str) -> None:
    from ..perturb import load_dynamics

    spec, label = load_dynamics(value)
    plan.run |= {"dynamics": label, "dynamics_model": spec.to_dict() if spec is not None else {}}


register_axis(Axis("latency", LatencyMs | str, _apply_latency,
                   f"in-loop latency: ms, {MEASURED!r} (the bundle's median measured latency) or a device profile "
                   "name (its p99 budget)", prepare=_prepare_latency))
register_axis(Axis("profile", str, _apply_profile,
                   "device profile: its p99 latency budget in the loop at its control rate (as edge-run --profile)",
                   prepare=_prepare_profile))
register_axis(Axis("noise", str, _apply_noise, "localization noise preset or file (edge-run --noise)",
                   prepare=_prepare_noise))
register_axis(Axis("localizer", Literal["raw", "fused", "map-matched", "map-matched+lane"], _apply_localizer,
                   "use the GNSS fixes raw, fused with odometry, map-matched, or map-matched with the lane "
                   "camera (edge-run --localizer)"))
register_axis(Axis("dynamics", str, _apply_dynamics, "vehicle dynamics preset or file (edge-run --dynamics)",
                   prepare=_prepare_dynamics))


def _prepare_perception(value: str, base: Path) -> str:
    from ..perturb import load_perception

    value = _perturbation_file(value, base)
    load_perception(value)
    return value


def _apply_perception(plan: EpisodePlan, value: str) -> None:
    from ..perturb import load_perception

    plan.env["perception"] = load_perception(value)[0]


register_axis(Axis("yield_cue", Literal["oracle", "perceived"], _set("env", "yield_cue"),
                   "what the stop disc marks: perceived (lights and stop signs; actors only as perceived tracks) or "
                   "oracle (actor stops too, from the true state); needs a suite with actors (edge-run --yield-cue)"))
register_axis(Axis("perception", str, _apply_perception, "perception preset or file (edge-run --perception)",
                   prepare=_prepare_perception))


#: A ``safety_filter`` setting resolved per policy and combination when the sweep expands: the filter
#: ``edge-run --safety-filter`` (no file) would run, from the bundle's manifest or the defaults for the loop's
#: control rate and latency.
SAFETY_ON = "on"


def _apply_safety_filter(plan: EpisodePlan, value: str) -> None:
    if value == "on":
        plan.run["safety_filter"] = SAFETY_ON
    else:
        plan.run |= {"safety_filter": {}, "safety_filter_source": "", "range_sensors": {}}


def _register_safety_filter_axis() -> None:
    """``safety_filter = ["off", "on"]`` where the closed-loop judge can put a policy behind the runtime safety
    filter (``RunConfig.safety_filter``); without it the axis does not exist and naming it is the unknown-axis
    error."""
    if "safety_filter" in RunConfig.__dataclass_fields__:
        register_axis(Axis("safety_filter", Literal["off", "on"], _apply_safety_filter,
                           "run the policy behind the runtime safety filter (edge-run --safety-filter)"))


_register_safety_filter_axis()

#: A ``stop_hold`` setting resolved per policy when the sweep expands: the hold ``edge-run --stop-hold`` (no H)
#: would run, the bundle manifest's ``stop_hold`` section or the defaults.
STOP_HOLD_ON = "on"


def _apply_stop_hold(plan: EpisodePlan, value: str) -> None:
    if value == "on":
        plan.run["stop_hold"] = STOP_HOLD_ON
    else:
        plan.run |= {"stop_hold": {}, "stop_hold_source": ""}


register_axis(Axis("stop_hold", Literal["off", "on"], _apply_stop_hold,
                   "hold the policy's stops beside it: the bundle manifest's hold, else the defaults "
                   "(edge-run --stop-hold)"))


# ---- the schema ------------------------------------------------------------------------------


Seed = Annotated[int, msgspec.Meta(ge=0, le=MAX_SEED)]


class SuiteSpec(msgspec.Struct, forbid_unknown_fields=True):
    file: str | None = None
    town_seeds: Annotated[list[Seed], msgspec.Meta(max_length=MAX_TOWN_SEEDS)] | str | Seed = HELD_OUT_TOWN_SEEDS_FROM
    routes_per_town: Annotated[int, msgspec.Meta(ge=1, le=MAX_ROUTES_PER_TOWN)] = 2
    town_scale: Literal[tuple(sorted(SCALES))] | None = None
    town_file: str | None = None
    controls: str | dict | None = DEFAULT_EVAL_CONTROLS


class RunSpec(msgspec.Struct, forbid_unknown_fields=True):
    max_time_s: Annotated[float, msgspec.Meta(gt=0, le=86_400)] | None = None
    threads: Annotated[int, msgspec.Meta(ge=1, le=1024)] = 1


def _sweep_model():
    """The schema of a sweep file, its ``[axes]`` table built from the registered axes."""
    axes = msgspec.defstruct(
        "Axes",
        [(a.name, Annotated[list[a.type], msgspec.Meta(min_length=1, max_length=MAX_AXIS_VALUES)] | None, None)
         for a in AXES.values()],
        forbid_unknown_fields=True,
    )
    return msgspec.defstruct(
        "SweepFile",
        [
            ("policies", Annotated[list[str], msgspec.Meta(min_length=1)]),
            ("name", versioned.FileName | None, None),
            ("seeds", Annotated[int, msgspec.Meta(ge=1, le=MAX_SEEDS)]
             | Annotated[list[Seed], msgspec.Meta(max_length=MAX_SEEDS)], 1),
            ("suite", SuiteSpec, msgspec.field(default_factory=SuiteSpec)),
            ("axes", axes | None, None),
            ("run", RunSpec, msgspec.field(default_factory=RunSpec)),
        ],
        forbid_unknown_fields=True,
    )


def _town_seeds(value, where: str) -> list[int]:
    if isinstance(value, list):
        seeds = value
    else:
        seeds = seed_list(str(value), f"{where}: suite.town_seeds", error=SweepError)
    if not seeds:
        raise SweepError(f"{where}: suite.town_seeds: expected a list of seeds >= 0 or a range such as \"1000-1003\"")
    return seeds


# ---- the loaded sweep ------------------------------------------------------------------------


@dataclass(frozen=True)
class PolicyRef:
    """A policy of the sweep: the expert, or a bundle folder (absolute path)."""

    label: str
    bundle: str | None = None

    @property
    def expert(self) -> bool:
        return self.bundle is None


@dataclass
class Sweep:
    """A validated sweep file, with paths resolved against the file's folder.

    ``run``: the fixed ``RunConfig`` settings of every episode (axes change them per combination). ``pinned``:
    the routes of an in-memory suite (``edge-run --sweep``'s), driven instead of ``suite``'s. ``load``: how
    bundles are loaded (``trusted_keys``, ``allow_native``, ``execution``): it changes speed, never decisions,
    so it is not part of an episode's key."""

    name: str
    policies: list[PolicyRef]
    seeds: list[int]
    suite: dict
    axes: dict[str, list]
    run: dict
    source: str = ""
    pinned: list[RouteCase] | None = None
    load: dict = field(default_factory=dict)

    def __post_init__(self):
        n = self.episode_count()
        if n > MAX_EPISODES:
            sizes = " x ".join(f"{len(v)} {k}" for k, v in self.axes.items())
            raise SweepError(
                f"{self.source or 'sweep'}: {n:,} episodes ({len(self.policies)} policies x {sizes or 'no axes'} x "
                f"{len(self.seeds)} seeds x routes), more than the {MAX_EPISODES:,} one sweep may run; "
                "split it into smaller sweeps"
            )

    def episode_count(self) -> int:
        """Episodes this sweep expands to, counted from the sizes of its parts (nothing is expanded)."""
        if self.pinned is not None:
            routes = len(self.pinned)
        elif self.suite.get("file"):
            routes = len(Suite.load(self.suite["file"]).cases)
        elif self.suite.get("town_file"):
            routes = int(self.suite.get("routes_per_town", 1))
        else:
            towns = 1 if "town_seed" in self.axes else len(self.suite.get("town_seeds") or ())
            routes = towns * int(self.suite.get("routes_per_town", 1))
        return math.prod([len(self.policies), len(self.seeds), routes, *(len(v) for v in self.axes.values())])

    def to_dict(self) -> dict:
        d = {"name": self.name, "policies": [p.__dict__ for p in self.policies], "seeds": self.seeds,
             "suite": self.suite, "axes": self.axes, "run": self.run, "source": self.source}
        if self.pinned is not None:
            d["pinned"] = [c.to_dict() for c in self.pinned]
        return d

    @property
    def combos(self) -> Iterator[dict[str, Any]]:
        """Every combination of the swept axis values, in registry order (axes not swept are absent), one at a
        time: the grid is never held whole."""
        names = [n for n in AXES if n in self.axes]
        return (dict(zip(names, values)) for values in itertools.product(*(self.axes[n] for n in names)))

    def cases(self, combo: dict[str, Any], seed: int) -> tuple[list[RouteCase], EpisodePlan]:
        """The routes of one combination and seed replicate, and what its axes set for each episode."""
        plan = EpisodePlan(suite={k: v for k, v in self.suite.items() if k != "file"}, run=dict(self.run))
        for name, value in combo.items():
            AXES[name].apply(plan, value)
        if self.pinned is not None or self.suite.get("file"):
            pinned = self.pinned if self.pinned is not None else Suite.load(self.suite["file"]).cases
            return [c if seed == 0 else replace(c, seed=_replicate_seed(c.seed, seed)) for c in pinned], plan
        s = plan.suite
        per = int(s["routes_per_town"])
        if s.get("town_file"):
            cases = [RouteCase(f"{Path(s['town_file']).stem}-r{ri:02d}", route_index=ri, seed=ri,
                               town_file=s["town_file"]) for ri in range(seed * per, (seed + 1) * per)]
            return cases, plan
        cases = [RouteCase(f"t{ts}-r{ri:02d}", town_seed=ts, route_index=ri, seed=episode_seed(ts, ri),
                           town_scale=s.get("town_scale"), controls=s.get("controls"))
                 for ts in s["town_seeds"] for ri in range(seed * per, (seed + 1) * per)]
        return cases, plan


def prepare_axes(axes: dict[str, list], base: Path, where: str, flag: str | None = None) -> dict[str, list]:
    """Check and normalise every axis value (``Axis.prepare``); a bad one is a SweepError naming it (as
    ``WHERE: axes.NAME[i]``, or ``FLAG NAME=VALUE`` for a command-line flag)."""
    out = {}
    for name, values in axes.items():
        prep = AXES[name].prepare
        if prep is None:
            out[name] = list(values)
            continue
        out[name] = []
        for i, v in enumerate(values):
            try:
                out[name].append(prep(v, base))
            except EdgeBCError as e:
                at = f"{flag} {name}={v}" if flag else f"{where}: axes.{name}[{i}]"
                raise SweepError(f"{at}: {e}") from None
    return out


def parse_controls(value, where: str) -> dict | None:
    """A ``controls`` setting (preset name, ``lights=0.4,...`` or a table) as the generator's shares."""
    if value is None:
        return None
    try:
        return ControlMix.parse(value).to_dict()
    except SimError as e:
        raise SweepError(f"{where}: {e}") from None


def _replicate_seed(seed: int, replicate: int) -> int:
    import numpy as np

    return int(np.random.SeedSequence([int(seed), int(replicate)]).generate_state(1)[0] & 0x7FFFFFFF)


def load_sweep(path: str | os.PathLike) -> Sweep:
    """Read and validate a sweep file; a bad one raises ``SweepError`` naming the file and the key."""
    path = Path(path)
    if not path.is_file():
        raise SweepError(f"sweep file not found: {path}")
    fix = "see edge-sweep --help for the file's keys"
    data = versioned.parse_toml(versioned.read_bytes(path, error=SweepError, fix=fix, limit=1 << 20), path,
                                error=SweepError, fix=fix)
    return sweep_from_dict(data, base=path.parent, where=str(path))


def sweep_from_dict(data: dict, base: Path = Path("."), where: str = "sweep") -> Sweep:
    try:
        spec = msgspec.convert(data, _sweep_model())
    except msgspec.ValidationError as e:
        msg = describe_validation_error(e)
        if msg.startswith("axes:") and "unknown field" in msg:
            msg += f" (the axes are {', '.join(AXES)})"
        raise SweepError(f"{where}: {msg}") from None
    axes = {k: v for k, v in (msgspec.structs.asdict(spec.axes) if spec.axes else {}).items() if v is not None}
    axes = prepare_axes(axes, base, where)
    latency_axes = [a for a in ("latency_ms", "latency", "profile") if a in axes]
    if len(latency_axes) > 1:
        raise SweepError(f"{where}: axes: {' and '.join(latency_axes)} both set the latency: sweep one of them")
    suite = msgspec.structs.asdict(spec.suite)
    suite["town_seeds"] = _town_seeds(suite["town_seeds"], where)
    suite["controls"] = parse_controls(suite["controls"], f"{where}: suite.controls")
    if suite["file"] and any(AXES[a].suite_level for a in axes):
        bad = next(a for a in axes if AXES[a].suite_level)
        raise SweepError(f"{where}: axes.{bad}: cannot vary the towns of a pinned suite.file")
    for key in ("file", "town_file"):
        if suite[key]:
            p = Path(suite[key]) if Path(suite[key]).is_absolute() else (base / suite[key])
            if not p.is_file():
                raise SweepError(f"{where}: suite.{key}: file not found: {p}")
            suite[key] = str(p.resolve())
    if suite["file"]:
        try:
            Suite.load(suite["file"])
        except SuiteError as e:
            raise SweepError(f"{where}: suite.file: {e}") from None
    seeds = list(range(spec.seeds)) if isinstance(spec.seeds, int) else list(spec.seeds)
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise SweepError(f"{where}: seeds: give a count >= 1 or a list of distinct seeds >= 0")
    policies, labels = [], set()
    for i, p in enumerate(spec.policies):
        if p == "expert":
            ref = PolicyRef("expert")
        else:
            folder = Path(p) if Path(p).is_absolute() else base / p
            if not (folder / "manifest.json").is_file():
                raise SweepError(f"{where}: policies[{i}]: no bundle at {folder} (a folder written by edge-export)")
            ref = PolicyRef(folder.name if folder.name not in labels else p, str(folder.resolve()))
        if ref.label in labels:
            raise SweepError(f"{where}: policies[{i}]: {p!r} is listed twice")
        labels.add(ref.label)
        policies.append(ref)
    name = spec.name or Path(where).stem
    return Sweep(name, policies, seeds, suite, axes, msgspec.structs.asdict(spec.run), source=where)


def config_key(config: dict) -> str:
    """The key of an episode: a digest of its full configuration (policy content, route, axes, seed, run)."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def folder_digest(path: str | os.PathLike) -> str:
    """A digest of a bundle folder's files (names and bytes): a re-exported bundle is a new policy."""
    h = hashlib.sha256()
    root = Path(path)
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        h.update(p.relative_to(root).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()[:20]
