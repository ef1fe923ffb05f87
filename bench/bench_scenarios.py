"""Scenario table: per scenario of the catalogue, the expert and an edgecnn int8 bundle trained on scenario data,
the bundle at its measured latency, at the ``jetson-nano`` profile's p99 latency budget and at 100 ms.

    python -m bench scenarios [--quick]
    python -m bench.bench_scenarios [--bundle DIR | --work DIR] [--routes 10] [--traffic light] [--workers 2]

Every run drives the same suite: edge-run's held-out default suite (town seeds 1000..), ``--routes`` routes per
scenario, every scenario of ``edge-run --list-scenarios``, background traffic ``--traffic``. Per scenario it
reports success, driving score, at-fault collisions by class, near misses per km and the minimum time-to-collision.
The latencies are fixed in-loop delays at the 10 Hz control rate, so only latency changes between the bundle's
three columns (``edge-run BUNDLE --scenario all --traffic light --latency-ms MS``).
Without ``--bundle`` it builds one with the ``make demo`` recipe plus actors, in ``--work`` (kept) or a temp
folder: edge-collect 20k frames, town seeds 0-9, DART 0.1, ``--scenario all --traffic light``; edge-train edgecnn;
edge-export int8 calibrated on the collected frames.
Targets: the bundle >= 95 % success and zero at-fault pedestrian collisions at its measured latency.
``--yield-cue`` (default ``perceived``: the suite's and the recipe's default with actors) says what the stop disc
marks; ``oracle`` rows (actor stops drawn from the true state: a planner with perfect perception) are labelled so.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import write_markdown, write_result

SLOW_LATENCY_MS = 100.0  # one whole control period at 10 Hz
PROFILE = "jetson-nano"
CLASSES = ("pedestrian", "vehicle", "static", "building")


def recipe(data: Path, run: Path, bundle: Path, quick: bool, traffic: str) -> list[list[str]]:
    """The commands that build the bundle (the ``make demo`` recipe with scenario actors)."""
    frames, towns, epochs = ("3000", "0-3", ["--epochs", "2"]) if quick else ("20000", "0-9", [])
    py = sys.executable
    return [
        [py, "-m", "edgebc.simharness.collect", "--out", str(data), "--frames", frames, "--town-seed", towns,
         "--dart-prob", "0.1", "--scenario", "all", "--traffic", traffic],
        [py, "-m", "edgebc.bc.cli", str(data), "--out", str(run), "--backbone", "edgecnn", "--threads", "2", *epochs],
        [py, "-m", "edgebc.export.cli", str(run), "--out", str(bundle), "--int8", "--calib", str(data)],
    ]


def build_bundle(work: Path, quick: bool, traffic: str, yield_cue: str = "perceived") -> tuple[Path, dict]:
    """Run the recipe in ``work``; returns the bundle folder and what the build saw (commands, dataset, test)."""
    data, run, bundle = work / "data", work / "run", work / "bundle"
    cmds = recipe(data, run, bundle, quick, traffic)
    cmds[0] += ["--yield-cue", yield_cue]
    t0 = time.perf_counter()
    for cmd in cmds:
        print("$", " ".join(cmd[2:]), flush=True)
        subprocess.run(cmd, check=True)
    return bundle, {"commands": [" ".join(c[2:]) for c in cmds], "build_s": round(time.perf_counter() - t0, 1),
                    **build_facts(data, run)}


def build_facts(data: Path, run: Path) -> dict:
    """The dataset's class counts and the trained model's held-out test figures (empty where they are missing)."""
    if not (data / "meta.json").is_file() or not (run / "metrics.json").is_file():
        return {}
    meta = json.loads((data / "meta.json").read_text())
    metrics = json.loads((run / "metrics.json").read_text())
    return {
        "dataset": {"frames": meta.get("frames"), "episodes": meta.get("episodes"),
                    "class_counts": meta.get("class_counts"), "scenarios": meta.get("scenarios"),
                    "traffic": meta.get("traffic")},
        "test_accuracy": metrics["test"]["accuracy"],
        "test_confusion": metrics["test"].get("confusion"),
        "classes": metrics.get("classes"),
    }


def scenario_figures(agg: dict) -> dict:
    """The table's figures from an ``aggregate`` dict."""
    s = agg.get("safety") or {}
    return {
        "episodes": agg["episodes"],
        "success_rate_pct": agg["success_rate_pct"],
        "driving_score_mean": agg["driving_score_mean"],
        "collisions_at_fault_by_class": agg.get("collisions_at_fault_by_class"),
        "collisions_not_at_fault_by_class": agg.get("collisions_not_at_fault_by_class"),
        "near_misses_per_km": s.get("near_misses_per_km"),
        "ttc_min_s": s.get("ttc_min_s"),
        "km_driven": agg.get("km_driven"),
        "collisions_at_fault_per_km": agg.get("collisions_at_fault_per_km"),
        "terminations": agg.get("terminations"),
        # behind a safety filter (edge-run --safety-filter): how often it stepped in, and the steps it capped speed
        **{k: agg[k] for k in ("safety_interventions_n", "safety_interventions_per_km", "safety_speed_cap_steps_n")
           if k in agg},
    }


def by_scenario(res: dict) -> dict:
    """Aggregate a run's episodes per scenario (and over all), with the harness's own ``aggregate``."""
    from edgebc.simharness.judge.scoring import EpisodeResult, aggregate

    fields = EpisodeResult.__dataclass_fields__
    groups: dict[str, list] = {}
    for e in res["episodes"]:
        groups.setdefault(e.get("scenario") or "none", []).append(EpisodeResult(**{k: e[k] for k in fields}))
    out = {name: scenario_figures(aggregate(eps)) for name, eps in groups.items()}
    out["all"] = scenario_figures(res["aggregate"])
    return out


def failures(res: dict) -> list[dict]:
    """Episodes that failed, or hit or nearly hit anything: where to look first."""
    out = []
    for e in res["episodes"]:
        cols = [{k: c.get(k) for k in ("with", "at_fault", "speed", "t")} for c in e.get("collisions", [])]
        if not e.get("success") or cols:
            out.append({"id": e["id"], "scenario": e.get("scenario"), "termination": e.get("termination"),
                        "completion_pct": e.get("completion_pct"), "collisions": cols})
    return out


def _fmt(v, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def figure_cells(f: dict, *between: str) -> list[str]:
    """A table row's figures: success, DS, at-fault collisions by class, ``between``, near misses / km, min TTC."""
    cls = f["collisions_at_fault_by_class"] or {}
    return [_fmt(f["success_rate_pct"]), _fmt(f["driving_score_mean"]), " / ".join(str(cls.get(k, 0)) for k in CLASSES),
            *between, _fmt(f["near_misses_per_km"], ".2f"), _fmt(f["ttc_min_s"], ".2f")]


def markdown(table: dict, runs: dict, scenarios: list[str]) -> str:
    """One row per scenario and run: the README's table."""
    head = ["scenario", "driver", "latency", "success %", "DS", "at-fault ped / veh / static / bldg",
            "near misses / km", "min TTC s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for sc in [*scenarios, "all"]:
        for run, info in runs.items():
            f = table[run].get(sc)
            if f is None:
                continue
            latency = f"{info['latency_ms']:.2f} ms" if info["latency_ms"] else "0 ms"
            lines.append("| " + " | ".join([sc, info["driver"], latency, *figure_cells(f)]) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_scenarios", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 routes per scenario, a briefly trained bundle")
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--bundle", help="an exported bundle to judge (default: build one with the recipe)")
    src.add_argument("--work", help="build the bundle in this folder and keep it (default: a temp folder)")
    ap.add_argument("--routes", type=int, default=None, help="routes per scenario (default 10, quick 2)")
    ap.add_argument("--traffic", default="light", help="background traffic of the suite and the recipe (default light)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--name", default="scenarios", help="result name: bench/results/NAME.json and NAME.md")
    ap.add_argument("--yield-cue", choices=("oracle", "perceived"), default="perceived",
                    help="what the stop disc marks in the suite and the recipe (default perceived)")
    a = ap.parse_args(argv)
    routes = a.routes or (2 if a.quick else 10)
    if routes < 1 or a.workers < 1:
        ap.error("--routes and --workers must be >= 1")

    from edgebc.runtime import load
    from edgebc.runtime.device import load_profile
    from edgebc.simharness.judge.evaluate import RunConfig, median_latency_ms, run_suite
    from edgebc.simharness.judge.suite import default_suite
    from edgebc.simharness.world.scenarios import parse_scenarios

    scenarios = parse_scenarios("all")
    suite = default_suite(routes, scenarios="all", traffic=a.traffic, yield_cue=a.yield_cue)
    budget_ms = load_profile(PROFILE).budget.latency_p99_ms
    with tempfile.TemporaryDirectory(prefix="bench-scenarios-") as tmp:
        if a.bundle:
            bundle = Path(a.bundle)  # beside its recipe's data/ and run/ (a --work folder) their facts are kept
            build = {"given": str(a.bundle), **build_facts(bundle.parent / "data", bundle.parent / "run")}
        else:
            work = Path(a.work or tmp)
            work.mkdir(parents=True, exist_ok=True)
            bundle, build = build_bundle(work, a.quick, a.traffic, a.yield_cue)
        measured = median_latency_ms(load(bundle, threads=1))
        runs = {
            "expert": {"driver": "expert", "latency_ms": 0.0, "source": "none"},
            "bundle": {"driver": "bundle", "latency_ms": measured, "source": "median measured at startup"},
            "bundle_budget": {"driver": "bundle", "latency_ms": budget_ms, "source": f"{PROFILE} p99 budget"},
            "bundle_100ms": {"driver": "bundle", "latency_ms": SLOW_LATENCY_MS, "source": "fixed"},
        }
        table: dict[str, dict] = {}
        detail: dict[str, dict] = {}
        for name, info in runs.items():
            cfg = (RunConfig(expert=True, plots=False, latency_source="none") if info["driver"] == "expert" else
                   RunConfig(bundle=str(bundle), latency_ms=info["latency_ms"], latency_source=info["source"],
                             plots=False))
            res = run_suite(suite, cfg, workers=a.workers, show_progress=False)
            table[name] = by_scenario(res)
            detail[name] = {"failures": failures(res), "wall_s": res["timing"]["wall_s"],
                            "steps_per_s_per_worker": res["timing"]["steps_per_s_per_worker"]}
            f = table[name]["all"]
            print(f"{name:14s} {info['latency_ms']:7.2f} ms  success {f['success_rate_pct']:6.1f} %  "
                  f"DS {f['driving_score_mean']:6.1f}  at fault {f['collisions_at_fault_by_class']}  "
                  f"near misses {_fmt(f['near_misses_per_km'], '.2f')}/km  min TTC {_fmt(f['ttc_min_s'], '.2f')} s  "
                  f"({res['timing']['wall_s']:.0f} s)", flush=True)
    b = table["bundle"]["all"]
    targets = {"bundle_success_ge_95": b["success_rate_pct"] >= 95.0,
               "bundle_zero_at_fault_pedestrian": (b["collisions_at_fault_by_class"] or {}).get("pedestrian", 0) == 0}
    if a.yield_cue == "oracle":
        runs = {k: v | {"driver": f"{v['driver']} (oracle cue)"} for k, v in runs.items()}
    md = markdown(table, runs, scenarios)
    print(md)
    write_result(a.name, {
        "quick": a.quick, "routes_per_scenario": routes, "traffic": a.traffic, "workers": a.workers,
        "yield_cue": a.yield_cue,
        "suite": {"name": suite.name, "episodes": len(suite.cases), "scenarios": scenarios},
        "bundle": str(bundle) if a.bundle else "built with the recipe", "build": build,
        "runs": runs, "table": table, "detail": detail, "targets": targets,
        "note": "latency_ms is the fixed in-loop delay per action at 10 Hz control; at fault = the scooter "
        "moving (>= 0.1 m/s) at contact; near misses = TTC < 1.0 s",
    })
    write_markdown(a.name, md, a.quick)
    return 0


if __name__ == "__main__":
    sys.exit(main())
