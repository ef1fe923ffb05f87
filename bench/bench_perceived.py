"""Does the judge see whether a policy sees? Perceived-mode scenario table: a bundle trained with the perceived-tracks
layer, the same bundle trained blind (the layer erased from the very same frames), and the expert's rule on the
perceived tracks (what this perception allows at best), beside the privileged expert.

    python -m bench perceived [--quick]
    python -m bench.bench_perceived [--work DIR] [--routes 2] [--traffic light] [--workers 2] [--perception camera]
        [--view camera|bev] [--runs ROW,ROW...] [--reuse RESULT.json]

Every run drives one suite: edge-run's held-out default suite (town seeds 1000..), ``--routes`` routes per
scenario, all six scenarios, ``--traffic`` background actors, ``--yield-cue perceived`` with ``--perception``.
In perceived mode the stop disc marks only lights and stop signs; an actor reaches the policy only as a perceived
track (occluded, late, noisy). The recipe (in ``--work``, kept and reused, or a temp folder): edge-collect
``--frames`` (20k) frames in town seeds 0-9, DART 0.1, ``--scenario all --traffic light`` (perceived, tracks layer
on: the defaults with actors; ``--encounter-s S`` ends each episode S s after its scenario starts, for a dataset
dense in encounters); the blind dataset is that dataset with every tracks-layer pixel (32..96) set to
0, which is exactly the image the env draws without the layer, so the two bundles see the same frames and the
same labels and differ in the layer alone; edge-train edgecnn on each; edge-export int8 calibrated on its data.
Rows: ``expert`` (true actors: the privileged teacher), ``expert-on-tracks`` (the same rule on the perceived tracks),
``tracks`` and ``blind`` at their measured latency, ``tracks`` at 100 ms; each bundle row has a ``_filter`` twin
(``tracks_filter``, ``blind_filter``, ``tracks_100ms_filter``) driven behind the range-sensor safety filter that
``edge-run --safety-filter`` runs at that latency. Only the bundles the chosen rows drive are built. ``--view bev``
collects the top-down view instead of the camera's (a bundle is always driven on the view in its manifest).
``--reuse`` takes the rows an earlier result of the same suite already holds instead of driving them again.
Targets (the issue's): the tracks bundle >= 95 % success and no at-fault pedestrian collision; at 100 ms at-fault
collisions in <= 2 % of episodes; near misses per km within 2x the expert-on-tracks'; the blind bundle at fault in
>= 20 % of episodes (else the suite does not test seeing).
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.bench_scenarios import SLOW_LATENCY_MS, _fmt, build_facts, by_scenario, failures, figure_cells
from bench.common import write_markdown, write_result
from edgebc.simharness.drivers.yielding import EXPERT_SEES


def blind_copy(src: Path, dst: Path) -> None:
    """``src`` (a dataset with the tracks layer) with the layer erased: what the env renders without it."""
    import cv2

    from edgebc.runtime.imagespec import TRACK_RANGE

    tmp = dst.with_name(dst.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "images").mkdir(parents=True)
    for p in sorted((src / "images").iterdir()):
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        img[(img >= TRACK_RANGE[0]) & (img <= TRACK_RANGE[1])] = 0
        cv2.imwrite(str(tmp / "images" / p.name), img)
    shutil.copy(src / "labels.csv", tmp / "labels.csv")
    meta = json.loads((src / "meta.json").read_text())
    meta["image_spec"].pop("tracks", None)
    meta["derived"] = {"from": str(src), "how": "every tracks-layer pixel (32..96) set to 0 (the blind ablation)"}
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
    tmp.rename(dst)


def build(work: Path, frames: int, traffic: str, epochs: list[str], encounter_s: float | None = None,
          view: str = "camera", bundles: tuple[str, ...] = ("tracks", "blind"), expert_sees: str = "truth") -> dict:
    """Data, blind data, runs and bundles (``bundles`` of tracks, blind) in ``work``, each step skipped when its
    output exists."""
    py = sys.executable
    data, blind = work / "data", work / "data_blind"
    steps = []
    if bundles and not data.exists():
        steps.append([py, "-m", "edgebc.simharness.collect", "--out", str(data), "--frames", str(frames),
                      "--town-seed", "0-9", "--dart-prob", "0.1", "--scenario", "all", "--traffic", traffic,
                      "--view", view, "--workers", "2", "--expert-sees", expert_sees,
                      *(["--encounter-s", f"{encounter_s:g}"] if encounter_s else [])])
    if bundles and data.exists():
        built_view = json.loads((data / "meta.json").read_text())["image_spec"].get("view", "camera")
        if built_view != view:
            raise SystemExit(f"{data} holds the {built_view} view, not {view}: pass --view {built_view} or "
                             "another --work")
    t0 = time.perf_counter()
    for cmd in steps:
        print("$", " ".join(cmd[2:]), flush=True)
        subprocess.run(cmd, check=True)
    if "blind" in bundles and not blind.exists():
        blind_copy(data, blind)
    facts = {}
    for name, d in (("tracks", data), ("blind", blind)):
        if name not in bundles:
            continue
        run, bundle = work / f"run_{name}", work / f"bundle_{name}"
        cmds = []
        if not run.exists():
            cmds.append([py, "-m", "edgebc.bc.cli", str(d), "--out", str(run), "--backbone", "edgecnn",
                         "--threads", "2", *epochs])
        if not bundle.exists():
            cmds.append([py, "-m", "edgebc.export.cli", str(run), "--out", str(bundle), "--int8", "--calib", str(d)])
        for cmd in cmds:
            print("$", " ".join(cmd[2:]), flush=True)
            subprocess.run(cmd, check=True)
        # bundle_bytes: every .onnx in the folder (the fp32 reference beside the int8 policy.onnx it deploys)
        facts[name] = build_facts(d, run) | {"bundle_bytes": sum(p.stat().st_size for p in bundle.rglob("*")
                                                                  if p.is_file() and p.suffix == ".onnx"),
                                             "policy_onnx_bytes": (bundle / "policy.onnx").stat().st_size}
    view_built = json.loads((data / "meta.json").read_text())["image_spec"].get("view") if bundles else None
    return {"build_s": round(time.perf_counter() - t0, 1), "view": view_built, "models": facts}


def at_fault_share(res: dict) -> float:
    """Share of episodes (%) with at least one at-fault collision."""
    eps = res["episodes"]
    hit = sum(any(c.get("at_fault") for c in e.get("collisions", [])) for e in eps)
    return round(100.0 * hit / max(len(eps), 1), 1)


def at_fault_per_km(f: dict) -> float | None:
    """At-fault collisions per km driven (from the counts, so rows of older results have it too)."""
    km = f.get("km_driven") or 0.0
    return sum((f["collisions_at_fault_by_class"] or {}).values()) / km if km > 0 else None


def markdown(table: dict, runs: dict, scenarios: list[str], shares: dict) -> str:
    head = ["scenario", "driver", "latency", "success %", "DS", "at-fault ped / veh / static / bldg",
            "at fault / km", "episodes at fault %", "near misses / km", "min TTC s"]
    filtered = any(info.get("safety_filter") for info in runs.values())
    if filtered:
        head.append("filter interventions / km")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for sc in [*scenarios, "all"]:
        for run, info in runs.items():
            f = table[run].get(sc)
            if f is None:
                continue
            cells = [sc, info["label"], f"{info['latency_ms']:.1f} ms",
                     *figure_cells(f, _fmt(at_fault_per_km(f), ".2f"), _fmt(shares[run].get(sc)))]
            if filtered:
                cells.append(_fmt(f.get("safety_interventions_per_km"), ".2f") if info.get("safety_filter") else "-")
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def reusable(path: str, meta: dict, built: dict) -> dict:
    """The rows of an earlier result ``path`` that drove this very suite with the very same bundles: {row: its
    table, shares, detail, run}. A bundle row is reused only where its bundle's held-out test figures match."""
    old = json.loads(Path(path).read_text())
    same = {k: old.get(k) for k in meta} == meta
    if not same:
        print(f"--reuse {path}: another suite ({ {k: old.get(k) for k in meta} } != {meta}); reusing nothing")
        return {}
    views = (old.get("build", {}).get("view") or "camera", built.get("view") or "camera")
    if views[0] != views[1]:
        print(f"--reuse {path}: another view ({views[0]}, this run {views[1]}); reusing nothing")
        return {}
    out = {}
    for row, run in old.get("runs", {}).items():
        bundle = "blind" if row.startswith("blind") else "tracks" if row.startswith("tracks") else None
        if bundle and bundle not in built["models"]:
            continue  # not asked for: this run built no such bundle
        if bundle and (old["build"]["models"].get(bundle, {}).get("test_confusion")
                       != built["models"].get(bundle, {}).get("test_confusion")):
            print(f"--reuse {path}: row {row} drove another {bundle} bundle; not reused")
            continue
        out[row] = {"table": old["table"][row], "shares": old["episodes_at_fault_pct"][row],
                    "detail": old["detail"][row] | {"reused_from": path}, "run": run}
    return out


def report(a, routes, suite, scenarios, perception, perception_name, built, runs, table, shares, detail) -> None:
    """Targets, the table and the JSON (written after every run, so a long bench keeps what it has driven)."""
    targets = {}
    if "tracks" in table:
        b = table["tracks"]["all"]
        targets["bundle_success_ge_95"] = b["success_rate_pct"] >= 95.0
        targets["bundle_zero_at_fault_pedestrian"] = (b["collisions_at_fault_by_class"] or {}).get("pedestrian", 0) == 0
        if "expert_on_tracks" in table and b["near_misses_per_km"] is not None:
            ref = table["expert_on_tracks"]["all"]["near_misses_per_km"] or 0.0
            targets["near_misses_within_2x_expert_on_tracks"] = b["near_misses_per_km"] <= 2 * max(ref, 1e-9)
    if "tracks_100ms" in shares:
        targets["bundle_100ms_at_fault_le_2pct_of_episodes"] = shares["tracks_100ms"]["all"] <= 2.0
    if "blind" in shares:
        targets["blind_at_fault_ge_20pct_of_episodes"] = shares["blind"]["all"] >= 20.0
    md = markdown(table, {k: runs[k] for k in table}, scenarios, shares)
    print(md)
    write_result(a.name, {
        "quick": a.quick, "routes_per_scenario": routes, "traffic": a.traffic, "workers": a.workers,
        "yield_cue": "perceived", "perception": perception_name, "perception_model": perception.to_dict(),
        "suite": {"name": suite.name, "episodes": len(suite.cases), "scenarios": scenarios},
        "build": built,
        "view": built.get("view"),
        "runs": {k: {"label": v["label"], "latency_ms": v["latency_ms"], "safety_filter": v.get("safety_filter", {})}
                 for k, v in runs.items() if k in table},
        "table": table, "episodes_at_fault_pct": shares, "detail": detail, "targets": targets,
        "note": "perceived yield cue: the disc marks lights and stop signs only; labels are the expert's on the "
        "true state (build.expert_sees = tracks: on the perceived tracks). at fault = the scooter moving "
        "(>= 0.1 m/s) at contact; near misses = TTC < 1.0 s",
    })
    write_markdown(a.name, md, a.quick)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_perceived", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 3k frames, 2 epochs, 1 route per scenario")
    ap.add_argument("--work", help="build (or reuse) the recipe's data, runs and bundles here (default: a temp folder)")
    ap.add_argument("--routes", type=int, default=None, help="routes per scenario (default 2, quick 1)")
    ap.add_argument("--frames", type=int, default=None, help="frames collected (default 20000, quick 3000)")
    ap.add_argument("--epochs", type=int, default=None, help="training epochs (default: edge-train's; quick 2)")
    ap.add_argument("--encounter-s", type=float, default=None,
                    help="collect with edge-collect --encounter-s S (episodes end S s after their scenario starts)")
    ap.add_argument("--traffic", default="light")
    ap.add_argument("--perception", default="camera", help="perception preset or file of the suite")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--expert-sees", choices=EXPERT_SEES, default="truth",
                    help="whose labels the recipe collects: the expert on the true actors (the privileged teacher) or "
                    "the same rule on the perceived tracks (edge-collect --expert-sees)")
    ap.add_argument("--view", choices=("camera", "bev"), default="camera",
                    help="the path image view the recipe collects (default camera)")
    ap.add_argument("--runs", default="expert,expert_on_tracks,tracks,blind,tracks_100ms",
                    help="which rows to drive (comma-separated): expert, expert_on_tracks, tracks, blind, "
                    "tracks_100ms, and each bundle row's twin behind the safety filter (tracks_filter, ...)")
    ap.add_argument("--reuse", metavar="RESULT.json",
                    help="take the rows an earlier result of the same suite and bundles holds instead of driving them")
    ap.add_argument("--name", default="perceived", help="result name: bench/results/NAME.json and NAME.md")
    a = ap.parse_args(argv)
    routes = a.routes or (1 if a.quick else 2)
    frames = a.frames or (3000 if a.quick else 20000)

    from edgebc.runtime import load
    from edgebc.simharness.judge.evaluate import RunConfig, median_latency_ms, run_suite
    from edgebc.simharness.judge.runconfig import safety_for_loop
    from edgebc.simharness.judge.suite import default_suite
    from edgebc.simharness.perturb import load_perception
    from edgebc.simharness.world.scenarios import parse_scenarios

    scenarios = parse_scenarios("all")
    perception, perception_name = load_perception(a.perception)
    suite = default_suite(routes, scenarios="all", traffic=a.traffic, yield_cue="perceived", perception=perception)
    wanted = [k for k in a.runs.split(",") if k]
    bundles = tuple(b for b in ("tracks", "blind") if any(k.startswith(b) for k in wanted))
    with tempfile.TemporaryDirectory(prefix="bench-perceived-") as tmp:
        work = Path(a.work or tmp)
        work.mkdir(parents=True, exist_ok=True)
        epochs = a.epochs or (2 if a.quick else None)
        built = build(work, frames, a.traffic, ["--epochs", str(epochs)] if epochs else [], a.encounter_s,
                      a.view, bundles, a.expert_sees)
        if (work / "data").exists():
            built["expert_sees"] = json.loads((work / "data" / "meta.json").read_text()).get("expert_sees", "truth")
        policies = {n: load(work / f"bundle_{n}", threads=1) for n in bundles}
        lat = {n: median_latency_ms(p) for n, p in policies.items()}
        every = {
            "expert": {"label": "expert (true actors)", "latency_ms": 0.0,
                       "cfg": RunConfig(expert=True, plots=False, latency_source="none")},
            "expert_on_tracks": {"label": "expert on tracks", "latency_ms": 0.0,
                                 "cfg": RunConfig(expert=True, expert_sees="tracks", plots=False,
                                                  latency_source="none")},
        }
        for row, n, fixed in (("tracks", "tracks", None), ("blind", "blind", None),
                              ("tracks_100ms", "tracks", SLOW_LATENCY_MS)):
            if n not in bundles:
                continue
            latency = lat[n] if fixed is None else fixed
            base = {"bundle": str(work / f"bundle_{n}"), "latency_ms": latency, "plots": False,
                    "latency_source": "median measured at startup" if fixed is None else "fixed"}
            label = "bundle (tracks layer)" if n == "tracks" else "bundle (blind)"
            every[row] = {"label": label, "latency_ms": latency, "cfg": RunConfig(**base)}
            # the filter edge-run --safety-filter runs at this latency (10 Hz loop, the scooter's assured brake)
            safety = safety_for_loop(policies[n], 10.0, latency)
            every[f"{row}_filter"] = {"label": label + " + safety filter", "latency_ms": latency,
                                      "safety_filter": safety["safety_filter"],
                                      "cfg": RunConfig(**base, **safety)}
        unknown = [k for k in wanted if k not in every]
        if unknown:
            raise SystemExit(f"--runs: unknown row(s) {', '.join(unknown)}; choose from {', '.join(every)}")
        runs = {k: every[k] for k in wanted}
        meta = {"routes_per_scenario": routes, "traffic": a.traffic, "perception": perception_name,
                "suite": {"name": suite.name, "episodes": len(suite.cases), "scenarios": scenarios}}
        old = reusable(a.reuse, meta, built) if a.reuse else {}
        table, shares, detail = {}, {}, {}
        for name, info in runs.items():
            if name in old:
                table[name], shares[name], detail[name] = old[name]["table"], old[name]["shares"], old[name]["detail"]
                info["latency_ms"] = old[name]["run"]["latency_ms"]
                print(f"{name:17s} reused from {a.reuse}", flush=True)
                report(a, routes, suite, scenarios, perception, perception_name, built, runs, table, shares, detail)
                continue
            res = run_suite(suite, info["cfg"], workers=a.workers, show_progress=False)
            table[name] = by_scenario(res)
            per = {}
            for e in res["episodes"]:
                per.setdefault(e.get("scenario") or "none", []).append(e)
            shares[name] = {sc: at_fault_share({"episodes": eps}) for sc, eps in per.items()}
            shares[name]["all"] = at_fault_share(res)
            detail[name] = {"failures": failures(res), "wall_s": res["timing"]["wall_s"]}
            f = table[name]["all"]
            print(f"{name:17s} {info['latency_ms']:6.1f} ms  success {f['success_rate_pct']:5.1f} %  "
                  f"at fault {f['collisions_at_fault_by_class']} in {shares[name]['all']} % of episodes  "
                  f"near misses {_fmt(f['near_misses_per_km'], '.2f')}/km ({res['timing']['wall_s']:.0f} s)",
                  flush=True)
            report(a, routes, suite, scenarios, perception, perception_name, built, runs, table, shares, detail)
    return 0


if __name__ == "__main__":
    sys.exit(main())
