"""``edge-sweep SPEC.toml``: run every combination of policies x axes x seeds x routes, and tabulate it.

The sweep file (see ``sweepspec``) expands to episodes; each runs as one task of ``simharness.pool``
(local processes, or one Ray task per episode) and is scored exactly as ``edge-run`` scores it. The
output folder holds:

- ``episodes.jsonl``: every finished episode's record, appended (and synced) as it finishes, keyed by a
  digest of its full configuration; an episode that raised is recorded with its error and the sweep goes on;
- ``results.csv`` and ``results.md``: one row per policy x combination of swept axes: success rate, driving
  score, collisions and infractions per km, each the mean over seed replicates with a 95 % confidence
  interval from Student's t (``mean +- t(0.975, n-1) * sd / sqrt(n)``; none for one seed);
  also stop signs and red lights run per controlled approach, and the latency and control rate actually used;
- ``results.json``: the same rows (and any other ``<name>_per_km`` figure of the aggregate) with the sweep;
- ``plots/<axis>.png``: those metrics against each swept axis (a latency axis marks each device profile's p99
  budget, so a device's margin shows at a glance);
- ``sweep.json``: the resolved sweep, which also marks the folder as an edge-sweep output.

Two combinations that configure identical episodes (two device profiles with one budget) each keep their row;
the episode runs once.

``--resume`` keeps the finished episodes of ``episodes.jsonl`` and runs only the rest (errors are tried
again), so a crash loses at most the episodes that were in flight. Changing the sweep file and resuming
runs only the episodes whose configuration is new.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from edgebc.runtime.atomic import atomic_write_bytes, atomic_write_json, atomic_write_text
from edgebc.runtime.cli import ArgumentParser, progress, run_cli
from edgebc.runtime.options import TRUST
from edgebc.runtime.outputs import OutputKind, check_output_dir

from ..options import BACKEND
from ..pool import Backend, run_tasks
from .drivers import make_driver, median_latency_ms
from .episode import env_kwargs, run_episode
from .runconfig import RunConfig, safety_for_loop, stop_hold_for
from .suite import RouteCase, make_env
from .sweepspec import (
    AXES,
    MEASURED,
    SAFETY_ON,
    STOP_HOLD_ON,
    PolicyRef,
    Sweep,
    SweepError,
    config_key,
    folder_digest,
    load_sweep,
    parse_controls,
)
from .sweeptables import axis_plots, results_csv, results_markdown, results_rows

OUTPUT_FORMAT = "edgebc.sweep_output"
OUTPUT_FORMAT_VERSION = 1
RECORDS = "episodes.jsonl"
OUTPUT = OutputKind("edge-sweep output", "sweep.json", OUTPUT_FORMAT)
RESULTS_FORMAT = "edgebc.sweep_results"
#: Envs a worker keeps (per town and control settings): building a town costs about a second.
ENV_CACHE = 3
#: Loaded drivers a worker keeps (per bundle and the settings a driver depends on).
DRIVER_CACHE = 4
#: RunConfig fields that change the world or the loop but never how a driver is built.
EPISODE_ONLY = {"control_hz", "latency_ms", "latency_source", "per_frame_latency", "max_time_s", "plots", "video",
                "suite", "noise", "noise_model", "dynamics", "dynamics_model", "latency_from", "latency_replay",
                "bundle_provenance"}


@dataclass(frozen=True)
class EpisodeTask:
    """One episode as shipped to a worker: its key and everything that decides its result."""

    key: str
    policy: str | None  # bundle name among the shipped files, or None for the expert
    case: RouteCase
    run: dict  # RunConfig fields
    env: dict  # extra DrivingEnv arguments from axes
    load: dict = None  # how the bundle is loaded (trusted keys, native code, providers): speed, not decisions


# ---- expansion -------------------------------------------------------------------------------


def expand(sweep: Sweep, measured: dict[str, float] | None = None) -> tuple[list[dict], dict[str, str]]:
    """Every episode of every combination as ``{"key", "config", "task"}`` (``distinct`` drops repeated keys), and
    the files to ship by name.

    ``measured`` maps a bundle digest to its median measured latency (ms) for ``latency = "measured"``; a bundle
    missing from it is measured now and added, so the caller can keep the values for a resume."""
    from edgebc.runtime import load

    measured = {} if measured is None else measured
    files, specs, digests, policies = {}, {}, {}, {}
    for p in sweep.policies:
        if not p.expert:
            # a broken bundle fails here, before any episode runs
            policies[p.label] = load(p.bundle, threads=1, **_trust(sweep.load))
            specs[p.label] = policies[p.label].spec.to_dict()
            digests[p.label] = folder_digest(p.bundle)
            files[f"bundle:{digests[p.label]}"] = p.bundle
    files |= {k: k for k in sweep.load.get("trusted_keys") or () if Path(k).is_file()}
    layouts = {}
    episodes = []
    for p in sweep.policies:
        for combo in sweep.combos:
            for seed in sweep.seeds:
                cases, plan = sweep.cases(combo, seed)
                for case in cases:
                    run = {"control_hz": 10.0, "latency_ms": 0.0, "threads": sweep.run.get("threads", 1),
                           "max_time_s": sweep.run.get("max_time_s")} | plan.run
                    run |= {"expert": p.expert, "image_spec": specs.get(p.label, run.get("image_spec", {}))}
                    if run["latency_ms"] == MEASURED:
                        run["latency_ms"] = 0.0 if p.expert else _measured(policies[p.label], digests[p.label],
                                                                           measured)
                    if run.get("safety_filter") == SAFETY_ON:
                        run |= safety_for_loop(policies.get(p.label), run["control_hz"], run["latency_ms"])
                    if run.get("stop_hold") == STOP_HOLD_ON:
                        run |= stop_hold_for(policies.get(p.label))
                    if case.town_file:
                        layouts.setdefault(case.town_file, _file_digest(case.town_file))
                    config = {
                        "policy": {"expert": True} if p.expert else {"bundle_digest": digests[p.label]},
                        "case": case.to_dict() | ({"town_file": layouts[case.town_file]} if case.town_file else {}),
                        "seed": seed,
                        "run": run,
                        "env": plan.env,
                    }
                    key = config_key(config)
                    name = None if p.expert else f"bundle:{digests[p.label]}"
                    episodes.append({"key": key, "policy": p.label, "axes": combo, "seed": seed, "config": config,
                                     "task": EpisodeTask(key, name, case, run, plan.env, sweep.load)})
    files |= {f: f for f in layouts}
    files |= {f: f for f in {e["config"]["run"].get("latency_from") for e in episodes} - {None}}
    return episodes, files


def distinct(episodes: list[dict]) -> list[dict]:
    """The episodes to run: one per key (two combinations may configure identical episodes, e.g. two device
    profiles with one budget; each keeps its row, and the episode runs once)."""
    seen: set[str] = set()
    return [e for e in episodes if not (e["key"] in seen or seen.add(e["key"]))]


def _trust(load_options: dict) -> dict:
    return {"trusted_keys": load_options.get("trusted_keys"), "allow_native": bool(load_options.get("allow_native"))}


def _measured(policy, digest: str, measured: dict[str, float]) -> float:
    if digest not in measured:
        measured[digest] = median_latency_ms(policy)
    return measured[digest]


def _file_digest(path: str) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:20]


# ---- worker side -----------------------------------------------------------------------------


class SweepWorker:
    """A worker's caches: one loaded policy per bundle, and the last few envs (towns x control settings).

    Reuse is safe: a policy's ``act`` keeps no state between frames, and ``reset`` rebuilds the PyBullet
    world exactly, so a cached env gives the result a fresh one would (the backend test checks it)."""

    def __init__(self, files):
        self.files = files
        self.drivers: dict[str, object] = {}
        self.envs: OrderedDict = OrderedDict()

    def driver(self, cfg):
        """The driver ``edge-run`` would build for ``cfg`` (so every option it wraps a policy with holds here),
        kept per bundle and driver-relevant settings: loading a bundle again for every episode would cost more
        than many episodes."""
        key = json.dumps({k: v for k, v in cfg.to_dict().items() if k not in EPISODE_ONLY}, sort_keys=True,
                         default=str)
        if key not in self.drivers:
            self.drivers[key] = make_driver(cfg)
            while len(self.drivers) > DRIVER_CACHE:
                self.drivers.pop(next(iter(self.drivers)))
        return self.drivers[key]

    def env(self, case: RouteCase, kwargs: dict):
        key = (case.town_key, json.dumps({k: str(v) for k, v in kwargs.items()}, sort_keys=True))
        env = self.envs.pop(key, None)
        if env is None:
            env = make_env(case, **kwargs)
        self.envs[key] = env
        while len(self.envs) > ENV_CACHE:
            self.envs.popitem(last=False)[1].close()
        return env

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()


def _init_worker(_arg, files) -> SweepWorker:
    return SweepWorker(files)


def _episode_task(worker, task: EpisodeTask) -> dict:
    w: SweepWorker = worker.state
    load = dict(task.load or {})
    if load.get("trusted_keys") is not None:  # the worker's copies on a Ray node
        load["trusted_keys"] = [worker.path(k) for k in load["trusted_keys"]]
    run = dict(task.run)
    if run.get("latency_from"):
        run["latency_from"] = worker.path(run["latency_from"])
    cfg = RunConfig(bundle=worker.path(task.policy), latency_source="fixed (sweep)", plots=False, **load, **run)
    case = task.case if not task.case.town_file else _with_town_file(task.case, worker.path(task.case.town_file))
    env = w.env(case, env_kwargs(cfg) | task.env)
    return run_episode(case, cfg, w.driver(cfg), None, env=env)


def _with_town_file(case: RouteCase, path: str) -> RouteCase:
    from dataclasses import replace

    return replace(case, town_file=path)


# ---- the output folder -----------------------------------------------------------------------


def open_output(out: Path, resume: bool, fresh: bool = False, inputs=()) -> dict[str, dict]:
    """Check that ``out`` may be written, and return the finished records already in it (by key).

    A folder that is neither empty nor an edge-sweep output is refused (nothing in it is touched). An earlier
    sweep there is continued with ``resume``, or started over with ``fresh``, which removes only the files an
    edge-sweep writes."""
    # force=True: a folder that is not a sweep is refused below, with the message that fits edge-sweep (it
    # has no --force); the shared check still refuses an input, the working directory or the home folder
    check_output_dir(out, OUTPUT, inputs=inputs, force=True)
    if out.is_dir() and any(out.iterdir()):
        if not OUTPUT.recognises(out):
            raise SweepError(f"--out {out} is not empty and not an edge-sweep output: choose another folder")
        if fresh:
            for name in (RECORDS, "results.csv", "results.md", "results.json", "sweep.json"):
                (out / name).unlink(missing_ok=True)
            shutil.rmtree(out / "plots", ignore_errors=True)
        elif not resume:
            raise SweepError(f"--out {out} holds a sweep already: --resume continues it, --fresh starts it over")
    out.mkdir(parents=True, exist_ok=True)
    return read_records(out / RECORDS)


def read_records(path: Path) -> dict[str, dict]:
    """The records of ``episodes.jsonl`` by key (the last one of a key wins); a line cut short by a crash is
    dropped from the file, so appending goes on from a clean line."""
    if not path.is_file():
        return {}
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        data = data[: data.rfind(b"\n") + 1]
        atomic_write_bytes(path, data)
    records = {}
    for line in data.decode("utf-8").splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue
        if isinstance(r, dict) and "key" in r:
            records[r["key"]] = r
    return records


class RecordLog:
    """``episodes.jsonl``, appended one synced line per finished episode."""

    def __init__(self, path: Path):
        self.f = open(path, "a", encoding="utf-8")

    def append(self, record: dict) -> None:
        self.f.write(json.dumps(record, sort_keys=True, separators=(",", ":")) + "\n")
        self.f.flush()
        os.fsync(self.f.fileno())

    def close(self) -> None:
        self.f.close()


# ---- the sweep -------------------------------------------------------------------------------


def run_sweep(sweep: Sweep, out: str | os.PathLike, backend: Backend, resume: bool = False, fresh: bool = False,
              show_progress: bool | None = None) -> dict:
    """Run the sweep's unfinished episodes into ``out`` and write its tables and plots; returns a summary."""
    out = Path(out)
    inputs = [sweep.source, sweep.suite.get("file"), sweep.suite.get("town_file"),
              *(p.bundle for p in sweep.policies)]
    inputs += [*(sweep.load.get("trusted_keys") or ()), sweep.run.get("latency_from"),
               *{c.town_file for c in sweep.pinned or () if c.town_file}]
    perturbations = (sweep.run.get("noise"), sweep.run.get("dynamics"), *sweep.axes.get("noise", ()),
                     *sweep.axes.get("dynamics", ()))
    inputs += [v for v in perturbations if isinstance(v, str) and Path(v).suffix in (".toml", ".json")]
    check_output_dir(out, OUTPUT, inputs=inputs, force=True)  # before the bundles load: a bad --out fails first
    measured = _earlier_measurements(out) if resume else {}
    every, files = expand(sweep, measured)
    episodes = distinct(every)
    records = open_output(out, resume, fresh, inputs)
    axes = [a for a in AXES if a in sweep.axes]
    marker = {"format": OUTPUT_FORMAT, "format_version": OUTPUT_FORMAT_VERSION, "sweep": sweep.to_dict(),
              "episodes": len(episodes), "measured_latency_ms": measured}
    atomic_write_json(out / "sweep.json", marker)
    todo = [e for e in episodes if "episode" not in records.get(e["key"], {})]
    by_key = {e["key"]: e for e in episodes}
    bar = progress(total=len(episodes), initial=len(episodes) - len(todo), desc=f"edge-sweep {sweep.name}",
                   unit="ep", disable=None if show_progress is None else not show_progress)
    log = RecordLog(out / RECORDS)
    ran = failed = 0
    try:
        for o in run_tasks(_episode_task, [e["task"] for e in todo], backend, init=_init_worker, files=files,
                           ordered=False, errors="record", bar=bar):
            e = by_key[o.task.key]
            rec = {"key": e["key"], "policy": e["policy"], "axes": e["axes"], "seed": e["seed"], "config": e["config"]}
            if o.error is not None:
                rec["error"] = o.error
                failed += 1
            else:
                timing = o.value["timing"] | {"task_wall_s": round(o.wall_s, 4), "task_cpu_s": round(o.cpu_s, 4)}
                rec |= {"episode": o.value["episode"], "timing": timing}
            records[e["key"]] = rec
            log.append(rec)
            ran += 1
    finally:
        log.close()
        bar.close()
    rows = results_rows(sweep, every, records)
    summary = {"episodes": len(episodes), "ran": ran, "skipped": len(episodes) - len(todo), "errors": failed}
    atomic_write_json(out / "results.json", {"format": RESULTS_FORMAT, "format_version": 1, "sweep": sweep.to_dict(),
                                             "axes": axes, "backend": backend.kind, "measured_latency_ms": measured,
                                             **summary, "rows": rows})
    atomic_write_text(out / "results.csv", results_csv(rows, axes))
    atomic_write_text(out / "results.md", results_markdown(sweep, rows, axes, backend.kind))
    for rel, png in axis_plots(rows, axes).items():
        atomic_write_bytes(out / rel, png)
    return summary | {"rows": rows, "out": str(out), "axes": axes}


def _earlier_measurements(out: Path) -> dict[str, float]:
    """The latencies an earlier run of this sweep measured (``latency = "measured"``), by bundle digest: a resume
    drives at the same values, so its episodes keep their keys."""
    try:
        marker = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
        return {str(k): float(v) for k, v in (marker.get("measured_latency_ms") or {}).items()}
    except (OSError, ValueError, TypeError, AttributeError):
        return {}


# ---- CLI -------------------------------------------------------------------------------------


def build_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="edge-sweep",
        description="Run every combination of policies, axes (latency, control rate, towns) and seeds in a sweep "
        "file, and write one results table (CSV, Markdown), plots against each axis and every episode's record.",
    )
    p.add_argument("spec", metavar="SPEC.toml", help="the sweep file")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/edge-sweep-<name>)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="keep the episodes already in --out and run the rest")
    g.add_argument("--fresh", action="store_true", help="start over: remove an earlier edge-sweep's files in --out")
    p.add_argument("--controls", metavar="MIX", default=None,
                   help="junction control mix of the generated towns, overriding the file's suite.controls: a preset "
                   "(default, eval, all) or lights=0.4,stop=0.2,all_way=0.3 (default: the file's, else eval)")
    BACKEND.add_to(p, help={"--workers": "parallel worker processes (with --backend ray and no address: the local "
                            "instance's CPUs)"})
    TRUST.add_to(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    a = build_parser().parse_args(argv)
    backend = BACKEND.from_args(a)
    trust = TRUST.from_args(a)
    sweep = load_sweep(a.spec)
    if a.controls is not None:
        if sweep.suite.get("file") or sweep.suite.get("town_file"):
            raise SweepError("--controls sets the junctions of generated towns: this sweep drives a suite or layout "
                             "file, whose own controls stand")
        sweep.suite["controls"] = parse_controls(a.controls, "--controls")
    if trust.trusted_keys is not None:
        missing = [k for k in trust.trusted_keys if not Path(k).is_file()]
        if missing:
            raise SweepError(f"--trusted-keys: no such file: {missing[0]}")
    sweep.load = {"trusted_keys": trust.resolved_keys(), "allow_native": trust.allow_native}
    out = Path(a.out or f"runs/edge-sweep-{sweep.name}")
    res = run_sweep(sweep, out, backend, resume=a.resume, fresh=a.fresh)
    print(f"edge-sweep {sweep.name}: {res['episodes']} episodes ({res['skipped']} kept from before, {res['ran']} run, "
          f"{res['errors']} errors) on {backend.kind}")
    axes = [x for x in AXES if x in sweep.axes]
    print(results_markdown(sweep, res["rows"], axes, backend.kind).split("\n\n", 2)[2], end="")
    print(f"results: {out / 'results.csv'}  {out / 'results.md'}  {out / 'results.json'}  records: {out / RECORDS}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("edge-sweep", _main, argv)


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["EpisodeTask", "PolicyRef", "expand", "main", "run_sweep"]
