"""``edge-run BUNDLE --sweep latency=0,45,100,200``: one edge-run per swept value, as an ``edge-sweep``.

The command line becomes a sweep: the bundle (or the expert) is its one policy, edge-run's suite its pinned
routes, every other edge-run option a fixed setting of every episode (the ``RunConfig`` edge-run would build,
so an option edge-run gains holds in its sweeps too), and each ``--sweep AXIS=V1,V2`` one axis; several make a
grid. ``--profile all`` (or ``--profile A,B``) is the ``profile`` axis: each device profile's p99 latency
budget in the loop at its control rate. It then runs through the same machinery as ``edge-sweep`` (the same
``episodes.jsonl``, ``--resume``), and its folder is an edge-sweep output: ``results.md`` / ``.csv`` /
``.json`` and ``plots/<axis>.png`` (success, driving score, collisions and infractions per km against the
swept value).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import msgspec

from .sweep import RECORDS, results_markdown, run_sweep
from .sweepspec import AXES, MEASURED, SAFETY_ON, PolicyRef, Sweep, SweepError, prepare_axes

#: RunConfig fields that are not settings of an episode: where the bundle is (the sweep ships it by digest),
#: labels, outputs, and how the bundle is loaded (``Sweep.load``: speed, never decisions).
NOT_EPISODE_SETTINGS = ("bundle", "expert", "latency_source", "plots", "video", "suite", "bundle_provenance",
                        "trusted_keys", "allow_native", "execution")
#: edge-run options that fix the in-loop latency, and the axes that sweep it.
LATENCY_AXES = ("latency", "latency_ms", "profile")


def is_sweep(a: argparse.Namespace) -> bool:
    """Whether edge-run's arguments ask for a sweep: ``--sweep``, or several ``--profile`` names (or ``all``)."""
    return bool(a.sweep) or bool(a.profile and (a.profile == "all" or "," in a.profile))


def axes_from_args(a: argparse.Namespace) -> dict[str, list]:
    """The swept axes of edge-run's ``--sweep`` and ``--profile`` flags, checked; a many-valued ``--profile``
    becomes the ``profile`` axis (and leaves ``a.profile`` empty, so edge-run's single-profile path skips it)."""
    if a.video:
        raise SweepError("--video records single episodes: run edge-run without --sweep for videos")
    axes: dict[str, list] = {}
    for text in a.sweep or ():
        name, sep, values = text.partition("=")
        name = name.strip()
        if not sep or not name or not values.strip():
            raise SweepError(f"--sweep {text!r}: give AXIS=V1,V2,... (e.g. latency=0,45,100,200)")
        if name not in AXES:
            raise SweepError(f"--sweep {name}: unknown axis (the axes are {', '.join(_run_axes())})")
        if AXES[name].suite_level:
            raise SweepError(f"--sweep {name}: edge-run drives one suite; vary towns in an edge-sweep file "
                             f"(the axes here are {', '.join(_run_axes())})")
        if name in axes:
            raise SweepError(f"--sweep {name} is given twice: list all its values in one --sweep {name}=...")
        axes[name] = [_value(name, v.strip(), text) for v in values.split(",")]
    if a.profile and (a.profile == "all" or "," in a.profile):
        from edgebc.runtime.device import profile_names

        if "profile" in axes:
            raise SweepError("give the profiles either as --profile A,B or as --sweep profile=A,B, not both")
        axes["profile"] = profile_names() if a.profile == "all" else [p.strip() for p in a.profile.split(",")]
        a.profile = None
    swept = [n for n in LATENCY_AXES if n in axes]
    if len(swept) > 1:
        raise SweepError(f"--sweep {' and '.join(swept)} both set the latency: sweep one of them")
    fixed = [f for f, v in (("--latency-ms", a.latency_ms), ("--profile", a.profile),
                            ("--measured-latency", a.measured_latency or None), ("--latency-from", a.latency_from))
             if v is not None]
    if swept and fixed:
        raise SweepError(f"--sweep {swept[0]} sets the latency of every episode: drop {fixed[0]}")
    if "safety_filter" in axes and (a.safety_filter is not None or a.range_sensors is not None):
        raise SweepError("--sweep safety_filter runs the filter edge-run --safety-filter would (the bundle's, or "
                         "the defaults for each loop): drop --safety-filter/--range-sensors")
    if "stop_hold" in axes and (a.stop_hold is not None or a.stop_hold_speed is not None):
        raise SweepError("--sweep stop_hold runs the hold edge-run --stop-hold would (the bundle's, or the "
                         "defaults): drop --stop-hold/--stop-hold-speed")
    if a.localizer is not None and "noise" in axes and "localizer" in axes:
        raise SweepError("--localizer fixes what --sweep localizer varies: drop one")
    return prepare_axes(axes, Path("."), "edge-run", flag="--sweep")


def _run_axes() -> list[str]:
    return [n for n, ax in AXES.items() if not ax.suite_level]


def _value(axis: str, text: str, flag: str):
    """A value of ``--sweep AXIS=...`` as the axis's type: an int or a float where it takes numbers, else text."""
    if not text:
        raise SweepError(f"--sweep {flag!r}: an empty value")
    tp = AXES[axis].type
    for cast in (float, int, str):
        try:
            return msgspec.convert(cast(text), tp)
        except (ValueError, msgspec.ValidationError):
            continue
    try:
        msgspec.convert(text, tp)
    except msgspec.ValidationError as e:
        raise SweepError(f"--sweep {axis}={text}: {e}") from None
    return text


def run_from_args(a: argparse.Namespace, cfg, suite, axes: dict[str, list], name: str, backend) -> int:
    """Run edge-run's sweep: ``cfg`` (the RunConfig edge-run built) gives every episode's fixed settings."""
    settings = {k: v for k, v in cfg.to_dict().items() if k not in NOT_EPISODE_SETTINGS}
    if cfg.latency_source == "median measured at startup":
        settings["latency_ms"] = MEASURED  # measured once per sweep and kept for a resume, not at every start
    if cfg.safety_filter_source == "defaults for this loop" and a.range_sensors is None:
        settings["safety_filter"] = SAFETY_ON  # its defaults follow each combination's rate and latency
    sweep = Sweep(
        name=f"{name}-{'-'.join(axes)}",
        policies=[PolicyRef("expert") if cfg.expert else PolicyRef(name, cfg.bundle)],
        seeds=[0],
        suite={},
        axes=axes,
        run=settings,
        source=a.suite or "",
        pinned=list(suite.cases),
        load={"trusted_keys": cfg.trusted_keys, "allow_native": cfg.allow_native, "execution": cfg.execution},
    )
    out = Path(a.out or f"runs/edge-run-{sweep.name}")
    res = run_sweep(sweep, out, backend, resume=a.resume, fresh=a.fresh)
    print(f"edge-run {name} sweep over {', '.join(axes)}: {res['episodes']} episodes ({res['skipped']} kept from "
          f"before, {res['ran']} run, {res['errors']} errors) on {backend.kind}")
    print(results_markdown(sweep, res["rows"], res["axes"], backend.kind).split("\n\n", 2)[2], end="")
    plots = [str(out / "plots" / f"{x}.png") for x in res["axes"] if (out / "plots" / f"{x}.png").is_file()]
    print(f"results: {out / 'results.md'}  {out / 'results.json'}  records: {out / RECORDS}"
          + (f"  plots: {'  '.join(plots)}" if plots else ""))
    return 0
