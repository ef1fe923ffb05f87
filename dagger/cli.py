"""``edge-dagger RUN --data DATA --out DIR``: DAgger rounds from a trained run (see ``edgebc.dagger.rounds``)."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Sequence

from edgebc.runtime.cli import ArgumentParser, float_in, int_in, run_cli
from edgebc.runtime.options import TRUST
from edgebc.runtime.outputs import check_output_dir
from edgebc.simharness.options import ACTORS, LATENCY, PERTURBATIONS

from .schedule import SCHEDULES


def build_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="edge-dagger",
        description="DAgger from a trained run: each round drive the current bundle in the harness, let the expert "
        "label every visited state, aggregate with the earlier data, retrain (warm start), export int8 and judge "
        "it on the held-out suite. Writes DIR/round-K/{data,train-data,run,bundle,eval}, DIR/rounds.json, "
        "DIR/rounds.md and DIR/rounds.png.",
    )
    p.add_argument("run", help="the starting run folder (edge-train --out), round 0")
    p.add_argument("--data", required=True, help="the dataset RUN was trained on (the expert's own data)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="folder to write; an existing one is replaced only if it is an edge-dagger folder or empty")
    p.add_argument("--force", action="store_true", help="replace an --out folder that is not an edge-dagger folder")
    p.add_argument("--resume", action="store_true",
                   help="go on with an interrupted DIR from its first missing step (same options)")
    g = p.add_argument_group("rounds")
    g.add_argument("--rounds", type=int_in(1, 100), default=3, help="DAgger rounds after the starting run")
    g.add_argument("--beta-schedule", choices=SCHEDULES, default="linear",
                   help="β per round k: linear 1 - k/N (0 in the last round) or exp decay^k")
    g.add_argument("--beta-decay", type=float_in(0, 1, lo_open=True, hi_open=True), default=0.5,
                   help="the exp schedule's decay")
    g.add_argument("--patience", type=int_in(1, 100), default=2,
                   help="stop after this many rounds without a better suite score (success, then driving score)")
    g.add_argument("--frames-per-round", type=int_in(1, 10_000_000), default=5000, help="frames collected per round")
    g.add_argument("--town-seed", default="0-9", help="collection towns (as edge-collect; never the suite's)")
    g.add_argument("--dart-prob", type=float_in(0, 1), default=0.0, help="DART on the expert's steps of a round")
    g.add_argument("--seed", type=int_in(0, 2**31 - 1000), default=0, help="round k drives routes of seed SEED + k")
    from edgebc.simharness.drivers.yielding import EXPERT_SEES

    g.add_argument("--expert-sees", choices=EXPERT_SEES, default="truth",
                   help="the expert that labels every visited state yields from the true actors (default: the "
                   "privileged teacher) or from the perceived tracks (as edge-collect --expert-sees: the teacher of "
                   "a bundle trained on --expert-sees tracks data)")
    PERTURBATIONS.add_to(p, title="perturbations while driving and judging (as edge-run)")
    LATENCY.add_to(p, title="latency while driving and judging", help={
        "--latency-from": "replay an edge-profile report's latencies while collecting and judging",
        "--latency-ms": "in-loop latency in the suite (default: each bundle's median measured, as edge-run)"})
    g = ACTORS.add_to(p, title="actors while collecting and judging (as edge-collect and edge-run)", help={
        "--scenario": "scenarios of the collection's route pairs and of the default suite (as edge-collect/edge-run)",
        "--traffic": "background actors of both (as edge-run)"})
    from edgebc.simharness.perturb import add_yield_arguments

    add_yield_arguments(g)
    g = p.add_argument_group("training and export per round")
    g.add_argument("--epochs", type=int_in(1, 10_000), default=None, help="epochs per round (default: RUN's)")
    g.add_argument("--lr", type=float_in(0, 10, lo_open=True), default=None, help="peak learning rate (default: RUN's)")
    g.add_argument("--threads", type=int_in(1, 1024), default=None, help="training threads (default: RUN's)")
    g.add_argument("--fp32", action="store_true", help="export fp32 bundles instead of int8 (as make demo)")
    g.add_argument("--min-agreement", type=float_in(0, 1), default=0.99,
                   help="edge-export's parity threshold: a round fails when its bundle agrees with its checkpoint on "
                   "fewer frames (labels of noisy observations leave more frames near a decision boundary)")
    g = p.add_argument_group("held-out suite")
    g.add_argument("--suite", metavar="FILE", default=None, help="a saved suite (edge-run --save-suite)")
    g.add_argument("--routes", type=int_in(1, 100_000), default=20, help="routes in the default suite")
    g.add_argument("--suite-town-seed", type=int_in(0, 2**31 - 1), default=1000,
                   help="first town of the default suite (held-out towns start at 1000)")
    g.add_argument("--maps", action="store_true", help="write edge-run's per-episode maps")
    p.add_argument("--workers", type=int_in(1, 1024), default=1, help="worker processes for driving and judging")
    TRUST.add_to(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    from .rounds import DAGGER_OUTPUT, DaggerConfig, DaggerError, run_dagger

    a = build_parser().parse_args(argv)
    trust = TRUST.from_args(a)
    if a.localizer is not None and a.noise is None:
        raise DaggerError("--localizer filters a --noise model: give --noise too")
    cfg = DaggerConfig(
        run=str(Path(a.run).resolve()), data=str(Path(a.data).resolve()), rounds=a.rounds,
        beta_schedule=a.beta_schedule, beta_decay=a.beta_decay, patience=a.patience,
        frames_per_round=a.frames_per_round, town_seeds=a.town_seed, dart_prob=a.dart_prob, seed=a.seed,
        expert_sees=a.expert_sees,
        noise=a.noise, localizer=a.localizer, dynamics=a.dynamics, scenario=a.scenario, traffic=a.traffic,
        yield_cue=a.yield_cue, perception=a.perception,
        latency_from=str(Path(a.latency_from).resolve()) if a.latency_from else None,
        epochs=a.epochs, lr=a.lr, threads=a.threads, int8=not a.fp32, min_agreement=a.min_agreement,
        suite=str(Path(a.suite).resolve()) if a.suite else None, routes=a.routes, suite_town_seed=a.suite_town_seed,
        latency_ms=a.latency_ms, maps=a.maps, workers=a.workers,
        trusted_keys=trust.resolved_keys(),
        allow_native=trust.allow_native,
    )
    cfg.validate()
    _check_inputs(cfg)
    files = PERTURBATIONS.from_args(a).files()
    inputs = [a.run, a.data, a.suite, a.latency_from, *files, *(a.trusted_keys or [])]
    check_output_dir(a.out, DAGGER_OUTPUT, inputs=inputs, force=a.force)
    state = run_dagger(cfg, a.out, resume=a.resume)
    print((Path(a.out) / "rounds.md").read_text(), end="")
    best = state["rounds"][state["best_round"]]
    print(f"best: round {best['round']} ({best['bundle']}); stopped: {state['stopped']}")
    print(f"wrote {a.out}/rounds.json, rounds.md, rounds.png and round-0..{len(state['rounds']) - 1}/")
    return 0


def _check_inputs(cfg) -> None:
    """Bad presets, files and suites fail here, in one line, before minutes of work."""
    from edgebc.simharness.collect import parse_town_seeds
    from edgebc.simharness.perturb import load_dynamics, load_latency_replay, load_noise

    from .rounds import DaggerError

    load_noise(cfg.noise, cfg.localizer)
    load_dynamics(cfg.dynamics)
    if cfg.latency_from:
        load_latency_replay(cfg.latency_from)
    parse_town_seeds(cfg.town_seeds)
    if cfg.expert_sees != "truth" and not (cfg.scenario or cfg.traffic):
        raise DaggerError(f"--expert-sees {cfg.expert_sees} labels from the perceived tracks of actors: give "
                          "--scenario and/or --traffic")
    if cfg.suite:
        from edgebc.simharness.judge.suite import Suite

        Suite.load(cfg.suite)


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("edge-dagger", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
