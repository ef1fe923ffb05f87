"""The per-scenario table of edge-run outputs, side by side: success, driving score, at-fault collisions by class,
at fault per km, episodes at fault, episodes blocked, steps the stop hold changed per km (``edge-run --stop-hold``),
near misses per km and the minimum TTC, per scenario and over all. With a perception model, the at-fault actor
collisions whose actor the scooter's perception had tracked for less than ``LATE_S`` before the contact (or not at
all: ``tracked_s`` of the collision event) are counted apart: within a second nothing the driver decides stops a
moving scooter (0.1 s of loop, then the brake's ramp), so those are the sensors' to answer for, the rest the driver's.

    python -m bench.scenario_table OUT[=LABEL] [OUT[=LABEL] ...] --name NAME

Each OUT is an ``edge-run --out`` folder (its ``results.json``). Writes ``bench/results/NAME.json`` (the figures,
the runs' configurations) and ``NAME.md`` (the table), so a closed-loop result driven by hand with edge-run is
kept in the same form as the benches' own.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bench.bench_perceived import at_fault_per_km, at_fault_share
from bench.bench_scenarios import _fmt, by_scenario, figure_cells
from bench.common import write_markdown, write_result

#: Tracked for less than this (s) before an at-fault contact: too late for any driver (see the module's text).
LATE_S = 1.0


def late_tracked(episodes: list[dict]) -> int | None:
    """At-fault actor collisions of ``episodes`` tracked for less than ``LATE_S`` before contact; None when no
    collision records ``tracked_s`` (no perception model, or results written before the field)."""
    hits = [c for e in episodes for c in e.get("collisions", ()) if c.get("at_fault") and "tracked_s" in c]
    return sum(c["tracked_s"] < LATE_S for c in hits) if hits else None


def figures(res: dict) -> dict:
    """{scenario: figures + at fault per km + episodes at fault %} of one edge-run ``results.json``."""
    table = by_scenario(res)
    per: dict[str, list] = {}
    for e in res["episodes"]:
        per.setdefault(e.get("scenario") or "none", []).append(e)
    per["all"] = res["episodes"]
    held = bool(res.get("config", {}).get("stop_hold"))
    for sc, f in table.items():
        eps = per.get(sc, [])
        f["at_fault_per_km"] = at_fault_per_km(f)
        f["episodes_at_fault_pct"] = at_fault_share({"episodes": eps})
        # A stalled policy is no safe one: the episodes that stood still until the judge ended them.
        f["episodes_blocked"] = sum(e.get("termination") == "blocked" for e in eps)
        km = f.get("km_driven") or 0.0  # the judge's own figure, as for at fault / km
        steps = sum((e.get("extra") or {}).get("stop_hold_steps_n", 0) for e in eps)
        f["stop_hold_steps_per_km"] = round(steps / km, 2) if held and km > 0 else None
        f["at_fault_tracked_late"] = late_tracked(eps)
    return table


def markdown(runs: dict[str, dict]) -> str:
    head = ["scenario", "driver", "latency", "success %", "DS", "at-fault ped / veh / static / bldg",
            "at fault / km", "episodes at fault %", f"of them tracked < {LATE_S:g} s", "blocked", "held steps / km",
            "near misses / km", "min TTC s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    scenarios = list(dict.fromkeys(sc for r in runs.values() for sc in r["table"] if sc != "all")) + ["all"]
    for sc in scenarios:
        for label, r in runs.items():
            f = r["table"].get(sc)
            if f is None:
                continue
            lines.append("| " + " | ".join([sc, label, f"{r['latency_ms']:.1f} ms",
                                            *figure_cells(f, _fmt(f["at_fault_per_km"], ".2f"),
                                                          _fmt(f["episodes_at_fault_pct"]),
                                                          _fmt(f["at_fault_tracked_late"], "d"),
                                                          str(f["episodes_blocked"]),
                                                          _fmt(f["stop_hold_steps_per_km"]))]) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("outs", nargs="+", metavar="OUT[=LABEL]", help="edge-run --out folders, each with a label")
    ap.add_argument("--name", required=True, help="results/NAME.json and NAME.md")
    a = ap.parse_args(argv)
    runs = {}
    for arg in a.outs:
        out, _, label = arg.partition("=")
        path = Path(out) / "results.json"
        try:
            res = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            print(f"scenario_table: cannot read {path}: {e}", file=sys.stderr)
            return 2
        cfg = res.get("config", {})
        runs[label or out] = {"dir": str(Path(out).resolve()), "latency_ms": float(cfg.get("latency_ms") or 0.0),
                              "config": cfg, "suite": cfg.get("suite"), "table": figures(res)}
    md = markdown(runs)
    print(md, end="")
    write_result(a.name, {"runs": runs})
    write_markdown(a.name, md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
