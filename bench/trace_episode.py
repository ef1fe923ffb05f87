"""Step one episode of an edge-run result again, by hand, and print what every layer of the driver decided in
the seconds before it ended (its first collision, or the judge's end): the policy's own action and p(stop), the
command after the stop hold and the safety filter, the privileged expert's action, the expert's rule on the
perceived tracks, and the nearest walker, true and tracked. When the episode ended in a collision with an actor,
also that actor: its true distance and speed, and its distance as tracked ('-': perception did not report it).

    python -m bench.trace_episode OUT/results.json EPISODE_ID [--window 8] [--json FILE]

The run is rebuilt from ``results.json`` (its config and suite) and driven through the judge's own loop
(``run_episode``), so the episode is the one the judge scored: the same seed, latency (fixed, per frame or
replayed), perception and wrappers. Reading the experts does not change the episode (neither keeps state the
drive depends on). This is how the README's traced contacts were found.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

from edgebc.runtime.actions import ACTIONS, Action
from edgebc.runtime.atomic import atomic_write_json
from edgebc.runtime.cli import progress
from edgebc.runtime.outputs import FileKind, OutputError, check_output_file
from edgebc.simharness.judge.drivers import make_driver
from edgebc.simharness.judge.episode import run_episode
from edgebc.simharness.judge.runconfig import RunConfig
from edgebc.simharness.judge.suite import Suite

#: What ``--json`` writes, recognised in an earlier file by its format field (anything else is refused).
TRACE_FILE = FileKind("episode trace", "edgebc.episode-trace")
ACTION_LETTERS = "".join(name[0].upper() for name in ACTIONS)  # F, L, R, S in id order


def _innermost(driver):
    """The driver inside the hold and filter wrappers: the policy (or expert) whose own action is traced."""
    while hasattr(driver, "inner"):
        driver = driver.inner
    return driver


def _first_collision(collisions) -> list[dict]:
    """The earliest of ``collisions``, as a list of one (empty when there is none)."""
    return sorted(collisions or [], key=lambda c: float(c.get("t", 0.0)))[:1]


def _by_id(items, actor_id):
    """The item with id ``actor_id``, or None."""
    return next((a for a in items if a.get("id") == actor_id), None)


def _nearest(xy, items, kind: str):
    """(distance, id) of the nearest item of ``kind`` to ``xy``, or (None, None)."""
    best = min(((math.hypot(a["x"] - xy[0], a["y"] - xy[1]), a.get("id")) for a in items if a.get("kind") == kind),
               default=(None, None))
    return best


def trace(results: dict, episode_id: str) -> dict:
    """Drive ``episode_id`` of an edge-run ``results`` dict again, through the judge's own loop
    (``run_episode``), and return its steps up to its first collision, that collision and how it ended."""
    fields = {f.name for f in dataclasses.fields(RunConfig)}
    cfg = RunConfig(**{k: v for k, v in results["config"].items() if k in fields})
    cfg = dataclasses.replace(cfg, plots=False, video=False, rerun=None)
    cases = [c for c in Suite.from_dict(results["suite"]).cases if c.id == episode_id]
    if not cases:
        raise KeyError(episode_id)
    driver = make_driver(cfg)
    inner = _innermost(driver)
    own: dict = {}
    decide = inner.decide

    def spy(obs, env):
        action, lat = decide(obs, env)
        own["action"], own["probs"] = action, getattr(inner, "last_probs", None)
        return action, lat

    inner.decide = spy
    steps = []
    judged = next((e for e in results.get("episodes", []) if e.get("id") == episode_id), {})
    first = _first_collision(judged.get("collisions"))
    hit_id = first[0].get("actor") if first else None  # the actor the judged episode first collided with
    bar = progress(desc=f"tracing {episode_id}", total=judged.get("steps"), unit="step")

    def record(env, info, action):
        st = env.state
        probs = own.get("probs")
        walker, walker_id = _nearest((st.x, st.y), info.get("actors", []), "pedestrian")
        track, _ = _nearest((st.x, st.y), info.get("tracks", []), "pedestrian")
        steps.append({
            "t": round(env.t, 2), "speed": round(st.speed, 3), "s": round(st.s, 2),
            "own": own.get("action"), "p_stop": None if probs is None else round(float(probs[Action.STOP]), 3),
            "command": action, "expert": int(env.expert_action()),
            "rule_on_tracks": int(env.perceived_expert_action(False)),
            "walker_m": None if walker is None else round(walker, 2), "walker_id": walker_id,
            "walker_track_m": None if track is None else round(track, 2),
        })
        if hit_id is not None:
            hit, hit_track = _by_id(info.get("actors", []), hit_id), _by_id(info.get("tracks", []), hit_id)

            def away(a):
                return None if a is None else round(math.hypot(a["x"] - st.x, a["y"] - st.y), 2)

            steps[-1] |= {"hit_id": hit_id, "hit_m": away(hit), "hit_track_m": away(hit_track),
                          "hit_speed": None if hit is None else round(math.hypot(hit["vx"], hit["vy"]), 2)}
        bar.update(1)

    with bar:
        episode = run_episode(cases[0], cfg, driver, on_decide=record)["episode"]
    hits = _first_collision(episode["collisions"])
    if hits:  # the steps decided before the collision's step landed
        steps = [r for r in steps if r["t"] < hits[0]["t"] - 1e-6]
    end = {"t": round(hits[0]["t"] if hits else episode["time_s"], 2), "termination": episode["termination"],
           "collisions": hits}
    return {"format": TRACE_FILE.format, "episode": episode_id, "config": cfg.to_dict(), "end": end, "steps": steps}


def table(tr: dict, window_s: float) -> str:
    """The last ``window_s`` seconds of a trace, a line a step."""
    a = ACTION_LETTERS
    t_end = tr["steps"][-1]["t"] if tr["steps"] else 0.0
    end = tr["end"]
    lines = [f"{tr['episode']}: stopped at {end.get('t')} s (its first collision or its end), termination "
             f"{end.get('termination') or '-'}, collisions {end.get('collisions') or '-'}",
             "    t  speed       s  own p(stop)  cmd  expert  rule  walker m (id)  track m"
             + (f"  hit actor {tr['steps'][0]['hit_id']}: m  m/s  track m" if tr["steps"] and "hit_id" in tr["steps"][0]
                else "")]
    for r in tr["steps"]:
        if r["t"] < t_end - window_s:
            continue
        p = "-" if r["p_stop"] is None else f"{r['p_stop']:.2f}"
        w = "-" if r["walker_m"] is None else f"{r['walker_m']:5.1f} ({r['walker_id']})"
        k = "-" if r["walker_track_m"] is None else f"{r['walker_track_m']:5.1f}"
        own = "-" if r["own"] is None else a[r["own"]]
        lines.append(f"{r['t']:5.1f}  {r['speed']:5.2f}  {r['s']:6.1f}    {own}  {p:>6}    {a[r['command']]}"
                     f"       {a[r['expert']]}     {a[r['rule_on_tracks']]}  {w:>13}  {k:>7}" + _hit_cells(r))
    return "\n".join(lines)


def _hit_cells(r: dict) -> str:
    """The collided actor's cells of a step: true distance, speed, tracked distance ('-' where none)."""
    if "hit_id" not in r:
        return ""
    cell = ("-" if r[k] is None else f"{r[k]:.1f}" for k in ("hit_m", "hit_speed", "hit_track_m"))
    return "  {:>17} {:>4} {:>8}".format(*cell)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", type=Path, help="an edge-run --out folder's results.json")
    ap.add_argument("episode", help="the episode id, as in results.json (e.g. pedestrian_crossing-t1001-r02)")
    ap.add_argument("--window", type=float, default=8.0, help="seconds before the end to print (default 8)")
    ap.add_argument("--json", type=Path, default=None, help="also write every step of the trace to this file (an "
                    "existing file is replaced only if it is an earlier trace)")
    ap.add_argument("--force", action="store_true", help="let --json replace a file that is not an earlier trace")
    args = ap.parse_args(argv)
    if args.json:
        try:
            check_output_file(args.json, TRACE_FILE, inputs=[args.results], force=args.force, flag="--json")
        except OutputError as e:
            print(f"trace_episode: {e}", file=sys.stderr)
            return 2
    try:
        results = json.loads(args.results.read_text())
    except (OSError, ValueError) as e:
        print(f"trace_episode: cannot read {args.results} ({e})", file=sys.stderr)
        return 2
    if not isinstance(results, dict) or not {"config", "suite"} <= results.keys():
        print(f"trace_episode: {args.results} is not an edge-run results.json (no config and suite)", file=sys.stderr)
        return 2
    try:
        tr = trace(results, args.episode)
    except KeyError:
        print(f"trace_episode: no episode {args.episode!r} in that run's suite", file=sys.stderr)
        return 2
    print(table(tr, args.window))
    if args.json:
        atomic_write_json(args.json, tr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
