"""The simulator's shared option groups: actors, perturbations, latency and the execution backend.

Each is declared once (an ``edgebc.runtime.options.OptionGroup``: a titled ``--help`` section and a typed config)
and taken by every command that drives the simulator:

    group          flags                                         taken by
    actors         --scenario --traffic --list-scenarios         edge-run, edge-collect
    perturbations  --noise --localizer --dynamics                edge-run, edge-collect, edge-dagger
    latency        --latency-ms --latency-from                   edge-run, edge-collect, edge-dagger
    backend        --workers --backend --ray-address             edge-run, edge-collect, edge-sweep

A flag every such command should take goes into its group's ``_declare_*`` function and config class here; a flag
only one command takes stays in that command's ``build_parser`` (it may add it to the group's section, which
``add_to`` returns).
"""
from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path

from edgebc.runtime.cli import int_in
from edgebc.runtime.options import Help, OptionGroup

from .pool import Backend, add_backend_args, backend_from_args

#: Files a perturbation flag may name instead of a preset.
PERTURBATION_FILES = (".toml", ".json")


# ---- actors: the walkers and cars of a drive ----------------------------------------------------


@dataclass(frozen=True)
class ActorOptions:
    """Which scripted scenarios each route drives (None: none) and the background traffic (None: none)."""

    scenario: str | None = None
    traffic: str | None = None


def _declare_actors(g, h: Help) -> None:
    from .world.actors import TRAFFIC_PRESETS

    g.add_argument("--scenario", metavar="NAME[,NAME...]", default=None,
                   help=h("--scenario", "drive every route once per scenario (see --list-scenarios; 'all' for "
                          "every one)"))
    g.add_argument("--traffic", metavar="DENSITY", default=None,
                   help=h("--traffic", f"background walkers and cars per km of road: a preset "
                          f"({', '.join(TRAFFIC_PRESETS)}), a number of walkers per km (cars: half as many) or "
                          "walkers=W,cars=C (default: none)"))
    g.add_argument("--list-scenarios", action=_ListScenarios, help="print the scenario catalogue and exit")


class _ListScenarios(argparse.Action):
    """``--list-scenarios`` prints the catalogue and exits, like ``--help``: a command's required flags are not
    asked for first."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, nargs=0, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        print(list_scenarios())
        parser.exit(0)


def list_scenarios() -> str:
    """The scenario catalogue, as ``--list-scenarios`` prints it: one scenario per paragraph of its module doc."""
    from .world import scenarios

    lines = [ln for ln in (scenarios.__doc__ or "").split("\n\n", 2)[-1].splitlines() if ln.strip()]
    return "\n".join(lines)


ACTORS = OptionGroup(
    "actors", "actors", _declare_actors,
    lambda a: ActorOptions(a.scenario, a.traffic),
    flags=("--scenario", "--traffic", "--list-scenarios"),
)


# ---- perturbations: the pose the path is drawn from, and the plant -----------------------------


@dataclass(frozen=True)
class Perturbations:
    """The localization error (a preset or file; None: the true pose), how fixes are used, and the dynamics."""

    noise: str | None = None
    localizer: str | None = None  # raw | fused | map-matched; None: the noise model's own
    dynamics: str | None = None

    def files(self) -> list[str]:
        """The files (not presets) these name: inputs an output folder must never replace."""
        return [f for f in (self.noise, self.dynamics) if f and Path(f).suffix.lower() in PERTURBATION_FILES]


#: ``--localizer bundle`` (edge-run): the map matcher the bundle's manifest ships, with its settings.
FROM_BUNDLE = "bundle"


def _declare_perturbations(g, h: Help, *, from_bundle: bool = False) -> None:
    from .world.dynamics import DYNAMICS_PRESETS
    from .world.localization import LOCALIZATION_PRESETS, LOCALIZERS

    noise, dynamics = ", ".join(LOCALIZATION_PRESETS), ", ".join(DYNAMICS_PRESETS)  # a new preset shows up here
    g.add_argument(
        "--noise",
        metavar="PRESET|FILE",
        default=None,
        help=h("--noise", f"localization error of the pose the path is drawn from: {noise}, or a TOML/JSON file "
               "(default: none)"),
    )
    g.add_argument(
        "--localizer",
        choices=(*LOCALIZERS, FROM_BUNDLE) if from_bundle else LOCALIZERS,
        default=None,
        help=h("--localizer", "use the GNSS fixes as they come (raw), fuse them with odometry and gyro in an "
               "EKF (fused), also match them to the town's lanes with a particle filter (map-matched), or that and "
               "the lane camera's offset from the lane centre (map-matched+lane)" + (
                   f"; {FROM_BUNDLE}: the map matcher the bundle's manifest ships, with its settings (the ones its "
                   "training images were drawn under), under the noise they were set for unless --noise names "
                   "another" if from_bundle else "")),
    )
    g.add_argument(
        "--dynamics",
        metavar="PRESET|FILE",
        default=None,
        help=h("--dynamics", f"vehicle dynamics: {dynamics}, or a TOML/JSON file (default: nominal)"),
    )


PERTURBATIONS = OptionGroup(
    "perturbations", "perturbations (each drawn per episode from its seed)", _declare_perturbations,
    lambda a: Perturbations(a.noise, a.localizer, a.dynamics),
    flags=("--noise", "--localizer", "--dynamics"),
)


# ---- latency: how long an action takes to take effect -------------------------------------------


@dataclass(frozen=True)
class LatencyOptions:
    """A fixed delay before each action takes effect (None: the command's default), or an edge-profile report
    whose raw per-frame latencies are replayed (None: none)."""

    latency_ms: float | None = None
    latency_from: str | None = None


def _declare_latency(g, h: Help) -> None:
    from edgebc.runtime.cli import float_in

    g.add_argument(
        "--latency-ms",
        type=float_in(0, 10_000),
        default=None,
        help=h("--latency-ms", "fixed delay before each action takes effect (default: the bundle's median "
               "measured latency; 0 without one)"),
    )
    g.add_argument(
        "--latency-from",
        metavar="PROFILE.json",
        default=None,
        help=h("--latency-from", "replay the raw per-frame latencies an edge-profile report measured (one per "
               "frame, seeded per episode)"),
    )


LATENCY = OptionGroup(
    "latency", "latency", _declare_latency,
    lambda a: LatencyOptions(a.latency_ms, a.latency_from),
    flags=("--latency-ms", "--latency-from"),
)


# ---- the execution backend: where episodes run --------------------------------------------------


def _declare_backend(g, h: Help, *, workers_default: int | None = None) -> None:
    g.add_argument(
        "--workers",
        type=int_in(1, 1024),
        default=min(4, os.cpu_count() or 1) if workers_default is None else workers_default,
        help=h("--workers", "parallel worker processes"),
    )
    add_backend_args(g)


#: Reads to the ``pool.Backend`` the flags ask for (``--ray-address`` without ``--backend ray`` is refused there).
BACKEND: OptionGroup[Backend] = OptionGroup(
    "backend", "execution backend", _declare_backend,
    lambda a: backend_from_args(a, a.workers),
    flags=("--workers", "--backend", "--ray-address"),
)
