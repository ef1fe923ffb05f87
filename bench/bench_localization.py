"""Localization under real GNSS: the perfect imitator's success per localizer, the pose errors, the update cost.

    python -m bench localization [--routes 20] [--noise consumer,urban-canyon] [--localizer raw,fused,map-matched]
                                 [--latency-ms 0,100] [--bundle LABEL=DIR ...] [--open-loop] [--workers 2] [--quick]
                                 [--filter KEY=VALUE ...]

The perfect imitator is the expert's own rule applied to the *observed* image (``label_from_image``: stop where
the stop disc is drawn, else steer by the drawn path's offset at the lookahead row; straight on where the path
is out of view): a policy that imitates the expert without error but sees what a deployed policy sees. Its
success is the ceiling any bundle trained on these images can reach, so it measures the observation, not a
model. It drives edge-run's held-out suite (towns 1000+) through the judge's own episode loop, so each row
has the judge's localization figures (pose error, lateral error across the lane, share of steps the drawn
path leaves the lane). ``--bundle`` adds exported bundles, judged the same way at their measured latency.
The map-matched filter's update cost (wall and thread CPU, µs per control step) is timed inside real
episodes. Each row also splits the pose error in the true pose's frame (along the direction of travel and
across it) and gives the correlation of the across part with the receiver's bias across: near 1, the
localizer follows the bias (and the scooter, steering by the estimate, rides that far off its lane).
``--filter KEY=VALUE`` overrides a field of the map-matched filter's ``MapMatchConfig`` (an ablation).
Writes ``results/localization.json`` and ``.md`` (``--quick``: 2 routes, ``localization_quick.*``).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from bench.common import write_markdown, write_result
from edgebc.simharness.judge.report import markdown_table
from edgebc.simharness.judge.suite import DEFAULT_EVAL_CONTROLS, HELD_OUT_TOWN_SEEDS_FROM, default_suite

#: The expert on the true pose: the image is still drawn from the estimate, but nobody steers by it (open loop).
TRUE_POSE = "expert-true-pose"


class ObservedExpert:
    """The expert's rule on the image the policy sees (not on the true state)."""

    name = "perfect-imitator"

    def decide(self, obs, env):
        from edgebc.simharness.drivers.expert import label_from_image

        a = label_from_image(obs, env.renderer)
        return (0 if a is None else a), 0.0


class _TimedUpdate:
    """Wraps a MapMatcher's update to time every call (wall and this thread's CPU)."""

    def __init__(self, fn, wall: list, cpu: list):
        self.fn, self.wall, self.cpu = fn, wall, cpu

    def __call__(self, *a):
        w0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        out = self.fn(*a)
        self.cpu.append((time.thread_time_ns() - c0) / 1e3)
        self.wall.append((time.perf_counter_ns() - w0) / 1e3)
        return out


class _ErrorSplit:
    """Wraps a driver to record, each step, the estimate's error and the receiver's bias in the true pose's frame
    (along the direction of travel, across it)."""

    def __init__(self, driver):
        self.driver, self.name, self.rows = driver, driver.name, []

    def reset(self):
        if hasattr(self.driver, "reset"):
            self.driver.reset()

    def decide(self, obs, env):
        st, (ex, ey, _) = env.state, env.est_pose
        c, s = math.cos(st.yaw), math.sin(st.yaw)
        dx, dy = ex - st.x, ey - st.y
        bx, by = env._localizer.gnss.bias
        self.rows.append((c * dx + s * dy, -s * dx + c * dy, -s * bx + c * by))
        return self.driver.decide(obs, env)


def _filter_overrides(pairs: list[str]) -> dict:
    from edgebc.runtime.localization import MapMatchConfig

    fields = MapMatchConfig.__dataclass_fields__
    out = {}
    for kv in pairs:
        k, _, v = kv.partition("=")
        if k not in fields:
            raise SystemExit(f"--filter {kv}: no such field; one of {', '.join(fields)}")
        out[k] = (v.lower() in ("1", "true", "yes")) if fields[k].type in ("bool", bool) else type(
            getattr(MapMatchConfig(), k))(float(v))
    return out


def _episode(job: tuple) -> dict:
    from edgebc.simharness.judge.evaluate import PolicyDriver, RunConfig, run_episode
    from edgebc.simharness.perturb import load_noise

    case, noise, localizer, latency_ms, bundle, overrides = job
    if overrides:  # an ablation: this worker's filter with some fields replaced
        import edgebc.simharness.world.localization as loc

        base = getattr(loc.map_match_config, "__wrapped__", loc.map_match_config)
        patched = lambda spec: dataclasses.replace(base(spec), **overrides)  # noqa: E731
        patched.__wrapped__ = base
        loc.map_match_config = patched
    spec, _ = load_noise(noise, localizer)
    expert = bundle in (None, TRUE_POSE)
    cfg = RunConfig(bundle=None if expert else bundle, expert=expert, latency_ms=latency_ms, plots=False,
                    noise=noise, noise_model=spec.to_dict())
    if bundle is None:
        driver = ObservedExpert()
    elif bundle == TRUE_POSE:
        from edgebc.simharness.judge.evaluate import ExpertDriver

        driver = ExpertDriver()
    else:
        from edgebc.runtime import load

        driver = PolicyDriver(load(bundle, threads=1))
    driver = _ErrorSplit(driver)
    from edgebc.simharness.judge.evaluate import env_kwargs
    from edgebc.simharness.judge.suite import make_env

    env = make_env(case, **env_kwargs(cfg))
    wall, cpu = [], []
    orig_reset = env.reset

    def reset(**kw):  # wrap the matcher the env builds on its first reset
        out = orig_reset(**kw)
        m = getattr(env._localizer, "matcher", None)
        if m is not None and not isinstance(m.update, _TimedUpdate):
            m.update = _TimedUpdate(m.update, wall, cpu)
        return out

    env.reset = reset
    try:
        ep = run_episode(case, cfg, driver, env=env)["episode"]
    finally:
        env.close()
    split = np.asarray(driver.rows).reshape(-1, 3)
    return {"episode": ep, "update_wall_us": wall, "update_cpu_us": cpu, "along_m": np.abs(split[:, 0]).mean(),
            "across_m": np.abs(split[:, 1]).mean(), "across_bias_corr": _corr(split[:, 1], split[:, 2])}


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1]) if len(a) > 2 and a.std() > 0 and b.std() > 0 else float("nan")


def update_cost(noise: str, updates: int = 3000, particles: int | None = None, lane_camera: bool = False) -> dict:
    """The filter's cost per control step alone (µs, wall and thread CPU): riding the longest lane of a held-out
    town at 3 m/s, again from its start whenever it ends (the restart untimed), a fix every other step and, with
    ``lane_camera``, the camera's reading every step (where the markings end, within 20 m of it): no simulator in
    the timed calls."""
    from edgebc.runtime.localization import LaneReading, MapMatcher
    from edgebc.simharness.world.localization import LOCALIZATION_PRESETS, lane_map, map_match_config
    from edgebc.simharness.world.roads import RoadNetwork
    from edgebc.simharness.world.town import generate_town

    net = RoadNetwork(generate_town(HELD_OUT_TOWN_SEEDS_FROM))
    lanes = lane_map(net)
    cfg = map_match_config(LOCALIZATION_PRESETS[noise])
    if particles:
        cfg = dataclasses.replace(cfg, particles=particles)
    t0 = time.perf_counter()
    m = MapMatcher(lanes, cfg)
    build_s = time.perf_counter() - t0
    pts = max((sg.points for sg in net.segments if sg.kind == "lane"),
              key=lambda p: float(np.hypot(*np.diff(p, axis=0).T).sum()))
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    s_all = np.arange(0.0, cum[-1], 0.3)
    xs, ys = np.interp(s_all, cum, pts[:, 0]), np.interp(s_all, cum, pts[:, 1])
    yaws = np.unwrap(np.arctan2(np.gradient(ys), np.gradient(xs)))
    rng = np.random.default_rng(0)
    wall, cpu = np.zeros(updates), np.zeros(updates)
    k = len(s_all)
    for i in range(updates):
        if k >= len(s_all):  # (re)start the ride at the lane's start: untimed
            m.reset(rng, (float(xs[0]), float(ys[0]), float(yaws[0])))
            k = 1
        fix = (float(xs[k]), float(ys[k]), float(yaws[k])) if i % 2 == 0 else None
        end = cum[-1] - s_all[k]
        lane = LaneReading(0.0, 0.0, float(end) if 0.5 <= end <= 20.0 else None) if lane_camera else None
        rate = float(yaws[k] - yaws[k - 1]) / 0.1
        w0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        m.update(3.0, rate, 0.1, fix, lane)
        cpu[i], wall[i] = (time.thread_time_ns() - c0) / 1e3, (time.perf_counter_ns() - w0) / 1e3
        k += 1
    return {"noise": noise, "particles": cfg.particles, "lane_camera": lane_camera, "updates": updates,
            "lane_m": round(float(cum[-1]), 1), "index_build_s": round(build_s, 3),
            "index_mb": round(m.grid.piece.nbytes / 1e6, 2),
            **{f"{k}_p{q}": round(float(np.percentile(v, q)), 1) for k, v in (("wall", wall), ("cpu", cpu))
               for q in (50, 99)}}


def label_agreement(folder: str) -> dict:
    """The share of a dataset's labels that the expert's rule reads off their own image (frames whose path is out
    of view skipped): 100 % when image and label agree, as in clean data without actors or DART."""
    import json
    from pathlib import Path

    from edgebc.runtime.dataset import load_dataset
    from edgebc.runtime.imagespec import ImageSpec
    from edgebc.simharness.drivers.expert import label_from_image
    from edgebc.simharness.world.render import PathRenderer

    ds = load_dataset(folder, progress=False)
    meta = json.loads((Path(folder) / "meta.json").read_text())
    renderer = PathRenderer(ImageSpec.from_dict(meta["image_spec"]))
    read = np.array([-1 if (a := label_from_image(im, renderer)) is None else a for im in ds.images])
    seen = read >= 0
    return {"data": str(folder), "frames": len(ds), "out_of_view": int((~seen).sum()),
            "agree_pct": round(100.0 * float(np.mean(read[seen] == ds.actions[seen])), 2),
            "perturbations": meta.get("perturbations")}


def _row(label: str, noise: str, localizer: str, latency_ms, results: list[dict]) -> dict:
    from edgebc.simharness.judge.scoring import EpisodeResult, aggregate

    fields = EpisodeResult.__dataclass_fields__
    eps = [EpisodeResult(**{k: r["episode"][k] for k in fields if k in r["episode"]}) for r in results]
    agg = aggregate(eps)
    row = {"driver": label, "noise": noise, "localizer": localizer, "latency_ms": latency_ms,
           "episodes": agg["episodes"], "success_pct": agg["success_rate_pct"],
           "driving_score": agg["driving_score_mean"],
           "collisions_at_fault": agg["collisions_at_fault"],
           **{k: agg.get(k) for k in ("pose_error_mean_m", "pose_error_p95_m", "lateral_error_mean_m",
                                       "lateral_error_p95_m", "path_off_lane_pct")}}
    if results:
        row["along_error_mean_m"] = round(float(np.mean([r["along_m"] for r in results])), 4)
        row["across_error_mean_m"] = round(float(np.mean([r["across_m"] for r in results])), 4)
        row["across_bias_corr"] = round(float(np.nanmean([r["across_bias_corr"] for r in results])), 3)
    wall = np.concatenate([r["update_wall_us"] for r in results]) if results else np.zeros(0)
    cpu = np.concatenate([r["update_cpu_us"] for r in results]) if results else np.zeros(0)
    if len(wall):
        row["update_us"] = {"n": int(len(wall)), "wall_p50": round(float(np.percentile(wall, 50)), 1),
                            "wall_p99": round(float(np.percentile(wall, 99)), 1),
                            "cpu_p50": round(float(np.percentile(cpu, 50)), 1),
                            "cpu_p99": round(float(np.percentile(cpu, 99)), 1)}
    return row


def table(rows: list[dict]) -> str:
    def f(v, nd=2):
        return "-" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))

    header = ["driver", "noise", "localizer", "latency ms", "episodes", "success %", "DS", "at-fault coll.",
              "pose err m (mean / p95)", "along / across m", "across-bias corr.", "lateral err m", "path off lane %",
              "update µs p50 / p99 (CPU)"]
    body = [[r["driver"], r["noise"], r["localizer"], f(r["latency_ms"], 0), r["episodes"], f(r["success_pct"], 1),
             f(r["driving_score"], 1), r["collisions_at_fault"],
             f"{f(r['pose_error_mean_m'])} / {f(r['pose_error_p95_m'])}",
             f"{f(r.get('along_error_mean_m'))} / {f(r.get('across_error_mean_m'))}", f(r.get("across_bias_corr")),
             f(r["lateral_error_mean_m"]),
             f(r["path_off_lane_pct"], 1),
             (f"{r['update_us']['cpu_p50']:.0f} / {r['update_us']['cpu_p99']:.0f}" if "update_us" in r else "-")]
            for r in rows]
    return markdown_table(header, body)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench localization", description=__doc__.split("\n\n")[0])
    ap.add_argument("--routes", type=int, default=20, help="held-out routes (edge-run's default suite)")
    ap.add_argument("--noise", default="consumer,urban-canyon", help="noise presets, comma-separated")
    ap.add_argument("--localizer", default="raw,fused,map-matched", help="localizers, comma-separated")
    ap.add_argument("--latency-ms", default="100", help="in-loop latencies of the perfect imitator (ms)")
    ap.add_argument("--bundle", action="append", default=[], metavar="LABEL=DIR",
                    help="also judge this bundle (at --bundle-latency-ms, on --bundle-localizer)")
    ap.add_argument("--bundle-latency-ms", type=float, default=100.0)
    ap.add_argument("--bundle-localizer", default="map-matched", help="the localizers the bundles ride on")
    ap.add_argument("--open-loop", action="store_true",
                    help="drive the expert on the true pose instead of the imitator (the estimate is judged, nobody "
                    "steers by it)")
    ap.add_argument("--filter", action="append", default=[], metavar="KEY=VALUE",
                    help="override a field of the map-matched filter's config (an ablation, e.g. lane_tau_s=1)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--name", default="localization")
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 routes")
    ap.add_argument("--label-agreement", nargs="+", metavar="DATA", help="only report, per dataset, the share of "
                    "labels the expert's rule reads off their own image; writes results/NAME_labels.json")
    ap.add_argument("--cost-only", action="store_true", help="only time the filter's update (no episodes); "
                    "writes results/localization_cost.json")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if args.label_agreement:
        rows = [label_agreement(d) for d in args.label_agreement]
        for r in rows:
            print(f"{r['data']}: {r['agree_pct']:.1f} % of {r['frames']} labels are the rule on their image")
        write_result(f"{args.name}_labels", {"rows": rows, "command": "python -m bench localization "
                                            "--label-agreement " + " ".join(args.label_agreement)})
        return 0
    load0 = os.getloadavg()
    cost = [update_cost(n, particles=p, lane_camera=cam) for n in args.noise.split(",") for p in (128, 256)
            for cam in (False, True)]
    if args.cost_only:
        for c in cost:
            print(c)
        write_result(f"{args.name}_cost", {"quick": args.quick, "rows": cost, "load_avg_before": list(load0),
                                           "command": "python -m bench localization --cost-only"})
        return 0
    if args.quick:
        args.routes = 2
    suite = default_suite(args.routes, HELD_OUT_TOWN_SEEDS_FROM, controls=DEFAULT_EVAL_CONTROLS)
    noises, locs = args.noise.split(","), args.localizer.split(",")
    lats = [float(v) for v in args.latency_ms.split(",")]
    groups = [("perfect-imitator", n, loc, lat, None) for n in noises for loc in locs for lat in lats]
    if args.open_loop:
        groups = [(TRUE_POSE, n, loc, 0.0, TRUE_POSE) for n in noises for loc in locs]
    for spec in args.bundle:
        label, _, folder = spec.partition("=")
        groups += [(label, n, loc, args.bundle_latency_ms, folder) for n in noises
                   for loc in args.bundle_localizer.split(",")]
    overrides = _filter_overrides(args.filter)
    jobs = [(dataclasses.replace(c), n, loc, lat, b, overrides) for (_, n, loc, lat, b) in groups for c in suite.cases]
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        out = list(pool.map(_episode, jobs, chunksize=1))
    wall = time.perf_counter() - t0
    rows, k = [], 0
    for label, n, loc, lat, _ in groups:
        rows.append(_row(label, n, loc, lat, out[k:k + len(suite.cases)]))
        k += len(suite.cases)
    md = (f"# Localization on {len(suite)} held-out routes (towns {HELD_OUT_TOWN_SEEDS_FROM}+)\n\n"
          "perfect imitator = the expert's rule on the observed image; update cost = the map-matched filter, "
          f"timed in these episodes on a shared host (load {load_before[0]:.1f} at start)\n\n" + table(rows) + "\n")
    print(md)
    cmd = (f"python -m bench localization --routes {args.routes} --noise {args.noise} --localizer {args.localizer} "
           f"--latency-ms {args.latency_ms}" + "".join(f" --bundle {b}" for b in args.bundle)
           + (f" --bundle-localizer {args.bundle_localizer}" if args.bundle_localizer != "map-matched" else "")
           + (" --open-loop" if args.open_loop else "") + "".join(f" --filter {kv}" for kv in args.filter)
           + (f" --name {args.name}" if args.name != "localization" else ""))
    write_result(args.name, {"quick": args.quick, "routes": len(suite), "rows": rows, "update_cost": cost,
                             "filter_overrides": overrides,
                             "command": cmd,
                             "wall_s": round(wall, 1), "workers": args.workers,
                             "load_avg_before": [round(x, 2) for x in load_before],
                             "load_avg_after": [round(x, 2) for x in os.getloadavg()]})
    write_markdown(args.name, md, args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
