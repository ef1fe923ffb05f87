"""`edge-run`: drive an exported bundle (or the expert) through the town on a route suite and score it.

The policy is loaded with ``edgebc.runtime.load`` (never torch) and sees only the env's path images;
its action takes effect after its inference latency, so a slow model pays for it in closed loop.
Episodes run in worker processes; each episode is seeded from the suite, so results do not depend on
the worker count.

Latency default: the bundle's *median* measured ``Policy.act`` latency, measured once at startup and
then applied as a fixed delay to every frame, so one run is deterministic whatever the worker count.
It is recorded in results.json (``config.latency_ms``): pass it back with ``--latency-ms`` to replay a
run exactly. (The env applies a delayed action at the next physics substep, 1/120 s, so every latency
within one substep has the same effect: a sub-millisecond model's runs repeat exactly anyway.)
``--measured-latency`` applies each frame's own measured latency instead (realistic, but not
reproducible run to run); ``--latency-from PROFILE.json`` replays edge-profile's raw samples, one per
frame, drawn from the episode's seed (the tail in the loop, and reproducible).

``--noise`` (localization error) and ``--dynamics`` (the plant) take a preset or a file (see
``simharness.perturb``); each is drawn per episode from the episode's seed and recorded in results.json
(``config.noise``, ``config.dynamics``; a randomised plant per episode under ``episodes[i].perturbation``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

from edgebc.runtime.cli import ArgumentParser, float_in, int_in, run_cli
from edgebc.runtime.options import PROVIDERS, TRUST
from edgebc.runtime.outputs import check_output_dir, check_output_file
from edgebc.runtime.stop_hold_config import (
    CREEP_SPEED_MPS,
    HOLD_S,
    LEAD_NEEDS_HOLD,
    LEAD_S,
    SPEED_NEEDS_HOLD,
    STANDOFF_NEEDS_HOLD,
    STANDOFF_S,
    SURE_STOP,
    check_lead,
    check_settings,
    check_standoff,
)

from ..drivers.yielding import EXPERT_SEES
from ..options import ACTORS, BACKEND, FROM_BUNDLE, LATENCY, PERTURBATIONS
from ..perturb import (
    add_yield_arguments,
    from_suite_record,
    load_dynamics,
    load_latency_replay,
    load_noise,
    suite_record,
)
from ..world.physics import PHYSICS_HZ
from ..world.scooter import SCOOTER_PRESETS, scooter_preset
from ..world.sensors import RANGE_SENSOR_PRESETS
from . import report, rerunlog, runsweep
from .drivers import median_latency_ms
from .runconfig import RESULTS_OUTPUT, EvalError, RunConfig, _safety_filter, stop_hold_for
from .runner import evaluate
from .suite import (
    DEFAULT_EVAL_CONTROLS,
    HELD_OUT_TOWN_SEEDS_FROM,
    ROUTES_PER_TOWN,
    SUITE_FILE,
    Suite,
    SuiteError,
    default_suite,
    resolve,
)
from .sweepspec import AXES


def build_parser() -> ArgumentParser:
    from ..world.town import CONTROL_PRESETS, SCALES

    p = ArgumentParser(
        prog="edge-run",
        description="Drive an exported policy bundle (or the expert) through the "
        "town on a route suite and score it CARLA-Leaderboard style.",
    )
    p.add_argument("bundle", nargs="?", help="bundle folder written by edge-export")
    p.add_argument(
        "--expert", action="store_true", help="drive the rule-based expert instead of a bundle (harness sanity check)"
    )
    g = p.add_argument_group("route suite")
    g.add_argument("--suite", metavar="FILE", help="a saved suite JSON (identical routes for every model)")
    g.add_argument(
        "--save-suite",
        metavar="FILE",
        help="write the suite (routes pinned by coordinates) to FILE; "
        "without BUNDLE/--expert only the suite is written",
    )
    g.add_argument(
        "--town-seed",
        type=int_in(0, 2**31 - 1),
        default=HELD_OUT_TOWN_SEEDS_FROM,
        help="first town seed of the default suite (edge-collect uses 0..999); with --town it seeds the route "
        "sampling in that layout (a layout's own params.seed only records how it was generated)",
    )
    g.add_argument("--routes", type=int_in(1, 100_000), default=10, help="episodes in the default suite")
    g.add_argument(
        "--routes-per-town",
        type=int_in(1, 100_000),
        default=ROUTES_PER_TOWN,
        help="routes per town before the next seed",
    )
    g.add_argument("--town", metavar="LAYOUT.json", help="drive a town layout file instead of generated towns")
    g.add_argument(
        "--town-scale", default=None, choices=sorted(SCALES), help="town generator scale (default: the generator's own)"
    )
    g.add_argument(
        "--controls",
        default=DEFAULT_EVAL_CONTROLS,
        metavar="MIX",
        help=f"share of generated junctions with lights / two-way stops / all-way stops: a preset "
        f"({', '.join(CONTROL_PRESETS)}) or lights=0.4,stop=0.2,all_way=0.3 (default {DEFAULT_EVAL_CONTROLS}: "
        "at least one controlled approach per 0.5 km; all: every junction controlled)",
    )
    g = ACTORS.add_to(p)
    add_yield_arguments(g)
    g.add_argument("--expert-sees", choices=EXPERT_SEES, default="truth",
                   help="with --expert: yield from the true actors (default) or from the perceived tracks "
                   "(the perception upper bound a policy could reach); tracks-held also holds a yield for 1 s past "
                   "its last conflict while faster than a creep")
    g = LATENCY.add_to(p, title="control and latency", help={"--latency-ms": "fixed in-loop latency per action "
                       "(default: the bundle's median measured latency; 0 for --expert)"})
    g.add_argument(
        "--control-hz",
        type=float_in(0, PHYSICS_HZ, lo_open=True),
        default=None,
        help="control rate (default: the --profile's rate, else 10)",
    )
    g.add_argument(
        "--profile",
        metavar="NAME",
        help="device profile: its p99 latency budget is the in-loop latency, "
        "its threads the runtime's, its control rate the loop's; several (A,B) or 'all' sweep them",
    )
    g.add_argument(
        "--measured-latency",
        action="store_true",
        help="apply each frame's own measured latency (realistic, not reproducible)",
    )
    g.add_argument(
        "--threads",
        type=int_in(1, 1024),
        default=None,
        help="onnxruntime threads per worker (default: 1, or the profile's)",
    )
    g.add_argument(
        "--max-time-s",
        type=float_in(0, 86_400, lo_open=True),
        default=None,
        help="episode time limit (default: scaled to route length)",
    )
    PERTURBATIONS.add_to(p, title="perturbations (each drawn per episode from its seed; judging keeps the truth)",
                         from_bundle=True)
    p.add_argument_group("the scooter").add_argument(
        "--scooter",
        choices=tuple(SCOOTER_PRESETS),
        default="rider",
        help="the scooter: rider (rider-limited 3 m/s^2 stop, jerk-limited) or sport (the earlier 6 m/s^2 step "
        "brake) (default: rider)",
    )
    g = p.add_argument_group("active safety filter")
    g.add_argument(
        "--safety-filter",
        nargs="?",
        const="",
        metavar="FILE",
        help="put range sensors on the scooter and run the policy behind edgebc.runtime.safety.SafetyFilter "
        "(stop when an obstacle is inside braking distance); FILE: a TOML/JSON config (format = "
        "\"edgebc.safety_filter\"); without FILE the bundle manifest's safety_filter section, else defaults "
        "with the latency of this loop",
    )
    g.add_argument(
        "--range-sensors",
        choices=sorted(RANGE_SENSOR_PRESETS),
        default=None,
        help="the simulated sensors the filter reads (default ultrasonic: 0.2-4 m, noise, 2 %% dropouts)",
    )
    g = p.add_argument_group("stop hold (runtime post-processor beside the policy)")
    g.add_argument(
        "--stop-hold",
        nargs="?",
        const=FROM_MANIFEST,
        metavar="H",
        help="hold the policy's stop for H s after it last said stop while the scooter is not slower than "
        "--stop-hold-speed (edgebc.runtime.stop_hold.StopHold); without H: the bundle manifest's stop_hold "
        f"section (edge-export --stop-hold), else {HOLD_S:g} s; composes with --safety-filter",
    )
    g.add_argument(
        "--stop-hold-speed",
        metavar="V",
        default=None,
        help=f"with --stop-hold: below V m/s the hold lets go (default {CREEP_SPEED_MPS:g}), so stop lines, "
        "lights and standing walkers release it",
    )
    g.add_argument(
        "--stop-hold-standoff",
        nargs="?",
        const=str(STANDOFF_S),
        metavar="S",
        help="with --stop-hold: a wait must end. After S s (default %(const)s) stood below the creep speed, a stop "
        f"with p(stop) < {SURE_STOP:g} is asked again of the frame with its tracks erased, and the scooter edges on "
        "as that answer says (a sure stop, a red light's disc, never); without it, the bundle manifest's "
        "(edge-export --stop-hold-standoff), if any",
    )
    g.add_argument(
        "--stop-hold-lead",
        metavar="S",
        default=None,
        help=f"with --stop-hold: the creep test reads the speed S s ahead at the present acceleration (default "
        f"{LEAD_S:g}; the bundle manifest's with a bare --stop-hold; 0: the speed as it is), so a scooter pulling "
        "away is held before its brake's ramp lets it overshoot the creep speed",
    )
    g = BACKEND.add_to(p, title="execution and outputs")
    g.add_argument(
        "--out",
        metavar="DIR",
        help="output folder (default runs/edge-run-<name>); an existing one is replaced only if it holds "
        "edge-run results or is empty",
    )
    g.add_argument("--force", action="store_true", help="replace an --out folder that does not hold edge-run results")
    g.add_argument("--no-plots", action="store_true", help="skip the per-episode PNG maps")
    g.add_argument("--rerun", metavar="FILE.rrd", help="log every step (path image, pose, actors, the policy's "
                   "probabilities, action, infractions) to a Rerun recording; view it with: rerun FILE.rrd")
    g.add_argument("--video", action="store_true", help="also write an MP4 per episode (path images beside the map)")
    g = p.add_argument_group("sweeps (one row per value; the output folder is an edge-sweep's)")
    g.add_argument(
        "--sweep",
        action="append",
        metavar="AXIS=V1,V2",
        help="run once per value of AXIS, every other option fixed; repeat for a grid. Axes: "
        f"{', '.join(n for n, ax in AXES.items() if not ax.suite_level)} (latency: ms, 'measured' or a profile name)",
    )
    sg = g.add_mutually_exclusive_group()
    sg.add_argument("--resume", action="store_true", help="keep the sweep's finished episodes in --out, run the rest")
    sg.add_argument("--fresh", action="store_true", help="start the sweep in --out over")
    TRUST.add_to(p)
    PROVIDERS.add_to(p)
    return p


def _build_suite(a) -> Suite:
    if a.suite:
        if a.scenario or a.traffic or a.yield_cue or a.perception:
            raise EvalError("--scenario, --traffic, --yield-cue and --perception build a suite; a saved --suite "
                            "already fixes them")
        return Suite.load(a.suite)
    from ..perturb import load_perception

    perception = load_perception(a.perception, needed=False)[0]
    if a.town and not Path(a.town).is_file():
        raise SuiteError(f"town layout not found: {a.town}")
    return default_suite(
        a.routes, a.town_seed, a.routes_per_town, town_file=a.town, town_scale=a.town_scale, controls=a.controls,
        scenarios=a.scenario, traffic=a.traffic, yield_cue=a.yield_cue, perception=perception,
    )


#: ``--stop-hold`` given without H: the bundle manifest's hold, else the defaults.
FROM_MANIFEST = ""


def _stop_hold(a, policy) -> tuple[dict, str]:
    """(StopHold settings, where they came from) for ``--stop-hold [H] [--stop-hold-speed V]``, already checked
    into floats by ``_main``; ({}, "") without it. Without H the bundle manifest's ``stop_hold`` section holds
    (checked by its schema), else HOLD_S; V replaces its creep speed."""
    if a.stop_hold is None:
        return {}, ""
    if a.stop_hold != FROM_MANIFEST:
        settings = {"hold_s": a.stop_hold, "creep_speed_mps": CREEP_SPEED_MPS, "lead_s": LEAD_S}
        source = "--stop-hold"
    else:
        found = stop_hold_for(policy)
        settings, source = found["stop_hold"], found["stop_hold_source"]
    if a.stop_hold_speed is not None:
        settings = settings | {"creep_speed_mps": a.stop_hold_speed}
    if a.stop_hold_standoff is not None:
        settings = settings | {"standoff_s": a.stop_hold_standoff, "sure_stop": settings.get("sure_stop", SURE_STOP)}
    if a.stop_hold_lead is not None:
        settings = settings | {"lead_s": a.stop_hold_lead}
    return settings, source


def _main(argv: Sequence[str] | None) -> int:
    a = build_parser().parse_args(argv)
    if a.stop_hold and a.bundle is None and not a.expert and Path(a.stop_hold, "manifest.json").is_file():
        a.bundle, a.stop_hold = a.stop_hold, FROM_MANIFEST  # `--stop-hold BUNDLE`: the flag took the bundle
    if a.expert and a.bundle:
        raise EvalError("give either BUNDLE or --expert, not both")
    if a.expert_sees != "truth" and not a.expert:
        raise EvalError("--expert-sees is for --expert (a bundle sees only its image)")
    if not a.expert and not a.bundle and not a.save_suite:
        raise EvalError("nothing to drive: give a BUNDLE folder or --expert (see edge-run --help)")
    sweep_axes = None
    if runsweep.is_sweep(a):
        sweep_axes = runsweep.axes_from_args(a)  # a many-valued --profile becomes an axis here
    elif a.resume or a.fresh:
        raise EvalError("--resume and --fresh continue or restart a sweep: give --sweep AXIS=V1,V2")
    latency_opts = (a.latency_ms, a.profile, a.measured_latency or None, a.latency_from)
    if sum(x is not None and x is not False for x in latency_opts) > 1:
        raise EvalError("choose one of --latency-ms, --profile, --measured-latency and --latency-from")
    map_match = _bundle_localizer(a) if a.localizer == FROM_BUNDLE else None  # sets a.localizer and a.noise
    noise, noise_name = load_noise(a.noise, a.localizer)  # bad names and files fail here, before any work
    if map_match is not None:
        noise = dataclasses.replace(noise, map_match=map_match)
    dynamics, dynamics_name = load_dynamics(a.dynamics)
    replay = load_latency_replay(a.latency_from) if a.latency_from else None
    if a.safety_filter and a.bundle is None and not a.expert and Path(a.safety_filter, "manifest.json").is_file():
        a.bundle, a.safety_filter = a.safety_filter, ""  # `--safety-filter BUNDLE`: the flag took the bundle
    if a.stop_hold_speed is not None and a.stop_hold is None:
        raise EvalError(SPEED_NEEDS_HOLD)
    if a.stop_hold_standoff is not None:
        if a.stop_hold is None:
            raise EvalError(STANDOFF_NEEDS_HOLD)
        if a.expert:
            raise EvalError("--stop-hold-standoff reads the policy's confidence in its stop; the expert has none")
        a.stop_hold_standoff = check_standoff(a.stop_hold_standoff)[0]
    if a.stop_hold_lead is not None:
        if a.stop_hold is None:
            raise EvalError(LEAD_NEEDS_HOLD)
        a.stop_hold_lead = check_lead(a.stop_hold_lead)
    if a.stop_hold is not None:  # bad values fail here, before any work; from here on they are floats
        hold_s, creep = check_settings(HOLD_S if a.stop_hold == FROM_MANIFEST else a.stop_hold,
                                       CREEP_SPEED_MPS if a.stop_hold_speed is None else a.stop_hold_speed)
        a.stop_hold = a.stop_hold if a.stop_hold == FROM_MANIFEST else hold_s
        a.stop_hold_speed = None if a.stop_hold_speed is None else creep
    if a.range_sensors is not None and a.safety_filter is None:
        raise EvalError("--range-sensors needs --safety-filter (the sensors feed the filter)")
    if a.safety_filter:
        from edgebc.runtime.safety import load_config

        safety_file = load_config(a.safety_filter)
    else:
        safety_file = None

    profile = None
    if a.profile:
        from edgebc.runtime.device import load_profile

        profile = load_profile(a.profile)
    control_hz = a.control_hz or (profile.budget.control_rate_hz if profile else 10.0)
    threads = a.threads or (profile.threads if profile else 1)
    execution = PROVIDERS.from_args(a)
    trust = TRUST.from_args(a)

    policy = None
    if a.bundle:
        from edgebc.runtime import load

        # Fail fast (exit 2) on a missing or corrupt bundle, or on a refused --providers request.
        policy = load(a.bundle, threads=threads, providers=execution, **trust.load_kwargs())

    name = "expert" if a.expert else (policy.name or Path(a.bundle).name) if policy else None
    out = Path(a.out or f"runs/edge-run-{name}")
    inputs: list = []  # what --out must never be, hold or lie in (evaluate() adds the suite's town files)
    if (policy is not None or a.expert) and sweep_axes is None:  # a sweep checks its own --out
        inputs = [a.bundle, a.suite, a.town, a.profile, a.latency_from, *(a.trusted_keys or [])]
        inputs += PERTURBATIONS.from_args(a).files()
        inputs += [a.safety_filter] if a.safety_filter else []
        check_output_dir(out, RESULTS_OUTPUT, inputs=inputs, force=a.force)
        if a.save_suite and Path(a.save_suite).resolve().is_relative_to(out.resolve()):
            raise EvalError(f"--save-suite {a.save_suite} lies inside --out {out}, which the results replace")
    if a.save_suite:  # never an input (a bundle's manifest), never a file edgebc did not write, unless --force
        check_output_file(a.save_suite, SUITE_FILE, inputs=[a.bundle, a.suite, a.town, a.latency_from, a.noise,
                                                            a.dynamics, a.safety_filter], force=a.force,
                          flag="--save-suite")
    suite = _build_suite(a)
    if suite.perturbations:  # a suite's perturbations hold unless a flag names another
        s_noise, s_noise_name, s_dyn, s_dyn_name, s_latency = from_suite_record(suite.perturbations, a.suite)
        if a.noise is None and s_noise is not None:
            noise, noise_name = s_noise, s_noise_name
            if a.localizer is not None:
                noise = dataclasses.replace(noise, localizer=a.localizer)
        if a.dynamics is None and s_dyn is not None:
            dynamics, dynamics_name = s_dyn, s_dyn_name
        if s_latency and replay is None and not any(x for x in latency_opts[:3] if x not in (None, False)):
            replay = load_latency_replay(s_latency)
    if a.save_suite:
        suite = resolve(suite, control_hz=control_hz)
        suite.perturbations = suite_record(noise, noise_name, dynamics, dynamics_name, replay)
        suite.save(a.save_suite)
        print(f"wrote suite {a.save_suite} ({len(suite)} routes)")
        if policy is None and not a.expert:
            return 0

    if a.latency_ms is not None:
        latency, source = a.latency_ms, "fixed (--latency-ms)"
    elif replay is not None:
        latency, source = replay.summary()["p50_ms"], f"replayed per frame from {replay.source}"
    elif profile is not None:
        latency, source = profile.budget.latency_p99_ms, f"profile {profile.name} p99 budget"
    elif a.measured_latency:
        latency, source = 0.0, "measured per frame"
    elif policy is not None:
        latency, source = median_latency_ms(policy), "median measured at startup"
    else:
        latency, source = 0.0, "none (expert)"

    safety, safety_source, sensors = _safety_filter(a, safety_file, policy, control_hz, float(latency))
    stop_hold, stop_hold_source = _stop_hold(a, policy)
    cfg = RunConfig(
        bundle=str(Path(a.bundle).resolve()) if a.bundle else None,
        expert=a.expert,
        expert_sees=a.expert_sees,
        control_hz=control_hz,
        latency_ms=float(latency),
        latency_source=source,
        per_frame_latency=a.measured_latency,
        threads=threads,
        max_time_s=a.max_time_s,
        plots=not a.no_plots,
        video=a.video,
        suite=a.suite or suite.name,
        execution=execution.to_dict() if execution else {},
        trusted_keys=trust.resolved_keys(),
        allow_native=a.allow_native,
        bundle_provenance=policy.provenance() if policy else {},
        noise=noise_name,
        noise_model=noise.to_dict() if noise is not None else {},
        scooter=a.scooter,
        scooter_model=scooter_preset(a.scooter).to_dict(),
        dynamics=dynamics_name,
        dynamics_model=dynamics.to_dict() if dynamics is not None else {},
        latency_from=replay.source if replay is not None else None,
        latency_replay=replay.summary() if replay is not None else {},
        safety_filter=safety,
        safety_filter_source=safety_source,
        range_sensors=sensors,
        stop_hold=stop_hold,
        stop_hold_source=stop_hold_source,
        rerun=rerunlog.check_target(a.rerun, sweep=sweep_axes is not None) if a.rerun else None,
    )
    if sweep_axes is not None:
        return runsweep.run_from_args(a, cfg, suite, sweep_axes, name, BACKEND.from_args(a))
    # evaluate() checks --out again, now knowing the suite's town files: the same rule, the same --force.
    results = evaluate(suite, cfg, out, workers=a.workers, backend=BACKEND.from_args(a), force=a.force, inputs=inputs)
    lat = "measured per frame" if a.measured_latency else f"{latency:g} ms ({source})"
    used = cfg.bundle_provenance.get("providers")
    on = f", on {', '.join(used)}" if used else ""
    print(f"edge-run {name}: {len(suite)} episodes, latency {lat}, control {control_hz:g} Hz{on}, "
          f"noise {noise_name}{f' ({noise.localizer})' if noise is not None else ''}"
          + (" with the bundle's map-matcher settings" if map_match is not None else "")
          + f", dynamics {dynamics_name}, scooter {a.scooter}"
          + (f", stop held {stop_hold['hold_s']:g} s above {stop_hold['creep_speed_mps']:g} m/s ({stop_hold_source})"
             if stop_hold else "")
          + (f", safety filter ({safety_source})" if safety else ""))
    print(report.summary_terminal(results))
    tm = results["timing"]
    print(
        f"harness: {tm['steps_per_s_per_worker']} control steps/s per worker ({tm['realtime_factor_per_worker']}x "
        "real time), "
        f"{tm['workers']} worker(s), {tm['wall_s']:.1f} s"
    )
    print(
        f"results: {out / 'results.json'}  summary: {out / 'summary.md'}"
        + (f"  maps: {out / 'maps'}" if cfg.plots else "")
        + (f"  rerun: {cfg.rerun}" if cfg.rerun else "")
    )
    return 0


def _bundle_localizer(a) -> dict:
    """``--localizer bundle``: the map matcher the bundle's manifest ships (its ``localizer`` section). Sets
    ``a.localizer`` to its method and, unless --noise names one, ``a.noise`` to the sensor model it was set for;
    returns its settings (MapMatchConfig fields)."""
    if not a.bundle:
        raise EvalError(f"--localizer {FROM_BUNDLE} takes the map matcher a BUNDLE ships; give one, or name a "
                        "localizer")
    from edgebc.runtime.manifest import read_bundle

    section = read_bundle(a.bundle, verify=False).manifest.localizer  # load() checks the artifacts later
    if section is None:
        raise EvalError(f"{a.bundle}: its manifest has no localizer section (its training data was not drawn under "
                        "map matching, or it was exported before edgebc recorded one); name a localizer instead")
    a.localizer = section.method
    if a.noise is None:
        a.noise = section.noise or "none"
    return dict(section.config)


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("edge-run", _main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
