"""Robustness of deployed bundles on the held-out suite: localization noise x vehicle dynamics x in-loop latency.

    python -m bench robustness --bundle bc=demo-bc/bundle --bundle dart=demo-out/bundle [--routes 20] [--quick]

Every bundle drives the same pinned held-out routes (edge-run's default suite: towns 1000+, the ``eval`` control
mix) under every combination of ``--noise`` presets (with ``--localizer``, default fused, as a scooter would run),
``--dynamics`` presets and ``--latency`` values (``measured``: the bundle's median act() latency on this host;
a device profile name: its p99 budget; or ms), and, once edge-run has a runtime safety filter, with it off and
on. It is one sweep (``simharness.judge.sweep``, the machinery of ``edge-sweep`` and ``edge-run --sweep``), so
``--out DIR`` keeps its episodes and a rerun with ``--out DIR`` resumes. Writes ``results/robustness.json`` (every
row, the commands, the host and its load) and ``results/robustness.md`` (the table); ``--quick`` is a smoke run
written to ``robustness_quick.*``. Without ``--bundle`` it drives ``demo-out/bundle`` (``make demo``'s) if there
is one. Each row: success, driving score, collisions per km, at-fault collisions with static bodies (obstacles,
buildings), stop signs and red lights run per approach.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from bench.common import write_markdown, write_result
from edgebc.simharness.judge import sweepspec
from edgebc.simharness.judge.report import markdown_table
from edgebc.simharness.judge.scoring import at_fault, collision_class
from edgebc.simharness.judge.suite import DEFAULT_EVAL_CONTROLS, HELD_OUT_TOWN_SEEDS_FROM, default_suite
from edgebc.simharness.judge.sweep import RECORDS, expand, read_records, run_sweep
from edgebc.simharness.judge.sweepspec import PolicyRef, Sweep, prepare_axes
from edgebc.simharness.perturb import load_noise
from edgebc.simharness.pool import Backend

DEFAULT_BUNDLE = Path("demo-out/bundle")
#: Collision classes (scoring's) that are static bodies: the safety filter's target is none at fault, any preset.
STATIC = ("static", "building")


def _bundles(specs: list[str]) -> list[PolicyRef]:
    refs = []
    for s in specs:
        label, sep, folder = s.partition("=")
        if not sep or not label or not folder:
            raise SystemExit(f"bench robustness: --bundle {s!r}: give LABEL=DIR")
        if not (Path(folder) / "manifest.json").is_file():
            raise SystemExit(f"bench robustness: --bundle {label}: no bundle at {folder}")
        if label in {r.label for r in refs}:
            raise SystemExit(f"bench robustness: --bundle label {label!r} is given twice")
        refs.append(PolicyRef(label, str(Path(folder).resolve())))
    return refs


def _csv(text: str) -> list:
    out = []
    for v in text.split(","):
        v = v.strip()
        try:
            out.append(float(v))
        except ValueError:
            out.append(v)
    return out


def static_collisions(every: list[dict], records: dict[str, dict]) -> dict[tuple, int]:
    """At-fault collisions with static bodies per (policy, axes) row, from the episode records."""
    out: dict[tuple, int] = {}
    for e in every:
        gk = (e["policy"], json.dumps(e["axes"], sort_keys=True))
        out.setdefault(gk, 0)
    seen = set()
    for r in records.values():
        if "episode" not in r or r["key"] in seen:
            continue
        seen.add(r["key"])
        gk = (r["policy"], json.dumps(r["axes"], sort_keys=True))
        n = sum(1 for c in r["episode"].get("collisions", []) if collision_class(c) in STATIC and at_fault(c))
        if gk in out:
            out[gk] += n
    return out


def table(rows: list[dict], axes: list[str]) -> str:
    def f(v, nd=1):
        return "-" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))

    header = ["bundle", *axes, "latency ms", "episodes", "success %", "driving score", "collisions / km",
              "static at-fault", "stop signs run %", "red lights run %"]
    body = [[r["policy"], *(f(r[a], 0) if isinstance(r[a], float) else r[a] for a in axes), f(r["latency_ms_used"]),
             r["episodes"], f(r["success_pct"]), f(r["driving_score"]), f(r["collisions_per_km"], 2),
             r["static_at_fault_collisions"], f(r["stop_sign_violation_pct"]), f(r["red_light_violation_pct"])]
            for r in rows]
    return markdown_table(header, body)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench robustness", description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", action="append", default=[], metavar="LABEL=DIR", help="a bundle to judge (repeat)")
    ap.add_argument("--routes", type=int, default=20, help="held-out routes per combination (default 20)")
    ap.add_argument("--routes-per-town", type=int, default=10, help="routes per town (edge-run's default 10)")
    ap.add_argument("--noise", default="none,consumer,urban-canyon", help="noise presets (or files), comma-separated")
    ap.add_argument("--localizer", choices=("raw", "fused", "map-matched", "map-matched+lane"), default="fused",
                    help="localizer for every noise preset")
    ap.add_argument("--dynamics", default="nominal,wet", help="dynamics presets (or files), comma-separated")
    ap.add_argument("--latency", default="measured,jetson-nano,100",
                    help="in-loop latencies: 'measured', a device profile name (its p99 budget) or ms")
    ap.add_argument("--safety-filter", choices=("auto", "off"), default="auto",
                    help="auto: also run each bundle with the safety filter on, where edge-run has one")
    ap.add_argument("--max-time-s", type=float, default=None, help="episode time limit (default: by route length)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--out", metavar="DIR", help="keep the sweep's episodes here (a rerun resumes); default: a temp "
                    "folder, removed")
    ap.add_argument("--name", default="robustness", help="results/<name>.json and .md (default robustness)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 routes of at most 20 s, fewer presets")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if not args.bundle and (DEFAULT_BUNDLE / "manifest.json").is_file():
        args.bundle = [f"demo={DEFAULT_BUNDLE}"]
    if not args.bundle:
        print("bench robustness: no --bundle given and no demo-out/bundle (make demo): nothing to measure")
        return 0
    policies = _bundles(args.bundle)
    if args.quick:
        args.routes, args.max_time_s = 2, args.max_time_s or 20.0
        args.noise, args.dynamics, args.latency = "none,consumer", "nominal", "measured,100"
    axes = {"noise": _csv(args.noise), "dynamics": _csv(args.dynamics), "latency": _csv(args.latency)}
    notes = []
    if args.safety_filter == "auto":
        if "safety_filter" in sweepspec.AXES:
            axes["safety_filter"] = ["off", "on"]
        else:
            notes.append("safety filter skipped: this edge-run has no --safety-filter (RunConfig.safety_filter)")
    axes = prepare_axes(axes, Path("."), "bench robustness", flag="--axis")
    suite = default_suite(args.routes, HELD_OUT_TOWN_SEEDS_FROM, args.routes_per_town, controls=DEFAULT_EVAL_CONTROLS)
    noise, label = load_noise(None, args.localizer)
    sweep = Sweep(name="robustness", policies=policies, seeds=[0], suite={}, axes=axes,
                  run={"threads": 1, "max_time_s": args.max_time_s, "noise": label, "noise_model": noise.to_dict()},
                  pinned=list(suite.cases))
    keep = args.out is not None
    out = Path(args.out) if keep else Path(tempfile.mkdtemp(prefix="bench_robustness.")) / "sweep"
    commands = [
        f"edge-run {p.bundle} --routes {args.routes} --routes-per-town {args.routes_per_town} --localizer "
        f"{args.localizer}" + (f" --max-time-s {args.max_time_s:g}" if args.max_time_s else "")
        + "".join(f" --sweep {a}={','.join(f'{v:g}' if isinstance(v, float) else str(v) for v in vs)}"
                  for a, vs in axes.items())
        for p in policies
    ]
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    try:
        res = run_sweep(sweep, out, Backend("process", args.workers), resume=keep)
        wall = time.perf_counter() - t0
        load_after = os.getloadavg()
        marker = json.loads((out / "sweep.json").read_text())
        every, _ = expand(sweep, dict(marker.get("measured_latency_ms") or {}))  # which rows share an episode
        static = static_collisions(every, read_records(out / RECORDS))
    finally:
        if not keep:
            shutil.rmtree(out.parent, ignore_errors=True)
    rows = res["rows"]
    for r in rows:
        r["static_at_fault_collisions"] = static[(r["policy"], json.dumps({a: r[a] for a in res["axes"]},
                                                                           sort_keys=True))]
    order = [a for a in ("noise", "dynamics", "latency", "safety_filter") if a in res["axes"]]
    rows.sort(key=lambda r: ([p.label for p in policies].index(r["policy"]), *(axes[a].index(r[a]) for a in order)))
    md = (f"# Robustness on {len(suite)} held-out routes (towns {HELD_OUT_TOWN_SEEDS_FROM}+, controls "
          f"{DEFAULT_EVAL_CONTROLS}), localizer {args.localizer}\n\n" + table(rows, order) + "\n"
          + "".join(f"\n{n}\n" for n in notes))
    print(md)
    result = {"quick": args.quick, "routes": len(suite), "localizer": args.localizer, "axes": axes,
              "bundles": {p.label: p.bundle for p in policies}, "episodes": res["episodes"], "errors": res["errors"],
              "wall_s": round(wall, 1), "load_avg_before": [round(x, 2) for x in load_before],
              "load_avg_after": [round(x, 2) for x in load_after], "workers": args.workers, "notes": notes,
              "commands": commands, "rows": rows}
    write_result(args.name, result)
    write_markdown(args.name, md, args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
