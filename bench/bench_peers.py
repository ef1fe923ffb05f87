"""edgebc beside the simulators a user would otherwise pick, on the same machine in the same run: highway-env
1.12 (``highway-v0`` and ``highway-fast-v0``, their default traffic, state observations), MetaDrive 0.4.3 where
its assets are on disk (its first ``reset()`` downloads them from GitHub otherwise; never estimated), and
edgebc's closed loop with busy traffic (with and without the camera perception model, and without actors), in
rounds that alternate so host load hits all.

Per simulator: policy steps/s per worker (one process, wall clock), policy steps per CPU-second (per core: the
process's own CPU time, steadier than wall time on a shared host), simulated frames (physics or kinematic
updates) per second, and the real-time factor (simulated s per wall s, and per CPU-s). Writes
``bench/results/peers.json`` + ``.md``.

    pip install -e '.[peers]'; python -m bench.bench_peers [--quick]
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import time
from pathlib import Path

from bench.common import RESULTS, write_result
from edgebc.runtime.atomic import atomic_write_text

#: What one policy step of each simulator does: the comparison is like for like only where these match.
INCLUDES = {
    "edgebc": "10 Hz control step: 12 PyBullet rigid-body substeps (120 Hz) of a jointed scooter with wheel "
              "contacts, every actor planned (IDM cars, walkers), contact checks, a 64x64 path image rendered, "
              "the expert's label and the info dict",
    "highway-env": "1 Hz policy step (its default): simulation_frequency kinematic-bicycle updates of every "
                   "vehicle (IDM + MOBIL), 2-D, Kinematics state observation, no rendering",
    "metadrive": "policy step of 0.1 s over Bullet physics with its default traffic, state observation, no window",
}


def _timed(run) -> tuple[float, float, int, int, float]:
    """Run ``run()`` -> (steps, frames, sim_s); returns (wall s, cpu s, steps, frames, simulated s)."""
    w0, c0 = time.perf_counter(), time.process_time()
    steps, frames, sim_s = run()
    return time.perf_counter() - w0, time.process_time() - c0, steps, frames, sim_s


def edgebc_runner(traffic: str | None, max_steps: int, perception: bool = False):
    """The expert in edgebc's closed loop; ``perception``: the camera perception model (line-of-sight rays,
    tracker) on, with the perceived-tracks layer drawn into every image, as in perceived-mode collection."""
    from edgebc.simharness.env import DrivingEnv
    from edgebc.simharness.world.render import ImageSpec
    from edgebc.simharness.world.town import generate_town

    seen = dict(yield_cue="perceived", perception="camera", image_spec=ImageSpec(tracks=True)) if perception else {}
    env = DrivingEnv(generate_town(0, "small"), traffic=traffic, **seen)
    route = iter(range(10**6))

    def run():
        steps = 0
        while steps < max_steps:
            k = next(route)
            obs, info = env.reset(seed=k, options={"route_index": k})
            while steps < max_steps:
                obs, _, term, trunc, info = env.step(info["expert_action"])
                steps += 1
                if term or trunc:
                    break
        return steps, steps * env.substeps, steps / env.control_hz

    return run, {"town": "generate_town(0, 'small')", "traffic": traffic or "none", "driver": "expert",
                 "control_hz": 10.0, "frames_per_step": 12, "perception": "camera" if perception else None}


def highway_runner(name: str, max_steps: int):
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    env = gym.make(name)
    cfg = env.unwrapped.config
    per = cfg["simulation_frequency"] / cfg["policy_frequency"]
    seed = iter(range(10**6))

    def run():
        steps = 0
        while steps < max_steps:
            env.reset(seed=next(seed))
            while steps < max_steps:
                _, _, term, trunc, _ = env.step(1)  # IDLE: keep lane and speed, as a cautious driver would
                steps += 1
                if term or trunc:
                    break
        return steps, steps * per, steps / cfg["policy_frequency"]

    info = {k: cfg[k] for k in ("simulation_frequency", "policy_frequency", "vehicles_count", "lanes_count",
                                "vehicles_density")} | {"observation": cfg["observation"]["type"], "action": "IDLE"}
    return run, info


_ASSETS_PROBE = ("import importlib.util, pathlib; s = importlib.util.find_spec('metadrive'); "
                 "print('missing' if s is None else pathlib.Path(s.origin).parent / 'assets')")


def metadrive_status(python: str | None = None) -> str | None:
    """None where MetaDrive can run offline in this interpreter; else why not, in a sentence. ``python``: another
    interpreter it may be installed in (its own venv: it pins opencv-python), probed for the assets only."""
    spec = importlib.util.find_spec("metadrive")
    if spec is None and python:
        probe = subprocess.run([python, "-c", _ASSETS_PROBE], capture_output=True, text=True, timeout=120)
        where = probe.stdout.strip()
        if where and where != "missing" and not Path(where).is_dir():
            return (f"metadrive-simulator 0.4.3 installs (in {python}'s environment), but its assets are not on "
                    f"disk ({where}); its first reset() downloads them from a GitHub release, which cannot be "
                    "reached from this host")
    if spec is None:
        return ("metadrive-simulator 0.4.3 is not installed in this environment (it needs panda3d 1.10.13 and "
                "opencv-python, which would replace the venv's opencv-python-headless)")
    assets = Path(spec.origin).parent / "assets"
    if not (assets / "textures").is_dir() and not (assets / "models").is_dir():
        return (f"metadrive-simulator installs, but its assets are not on disk ({assets}); its first reset() "
                "downloads them from a GitHub release, which cannot be reached from this host")
    return None


def metadrive_runner(max_steps: int):
    from metadrive.envs import MetaDriveEnv

    env = MetaDriveEnv({"use_render": False, "traffic_density": 0.2, "num_scenarios": 10, "log_level": 50})

    def run():
        steps = 0
        while steps < max_steps:
            env.reset()
            while steps < max_steps:
                _, _, term, trunc, _ = env.step([0.0, 0.3])
                steps += 1
                if term or trunc:
                    break
        dt = env.config["physics_world_step_size"] * env.config["decision_repeat"]
        return steps, steps * env.config["decision_repeat"], steps * dt

    return run, {"traffic_density": 0.2, "observation": "state", "use_render": False}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 short round instead of 3")
    ap.add_argument("--metadrive-python", metavar="PYTHON",
                    help="an interpreter with metadrive-simulator installed (its own venv), checked for its assets")
    args = ap.parse_args(argv)
    rounds = 1 if args.quick else 3
    budget = {"edgebc": 300, "highway-v0": 8, "highway-fast-v0": 30, "metadrive": 200}  # policy steps per round
    runners, config = {}, {}
    for key, make in (("edgebc busy", lambda: edgebc_runner("busy", budget["edgebc"])),
                      ("edgebc busy+perception", lambda: edgebc_runner("busy", budget["edgebc"], perception=True)),
                      ("edgebc none", lambda: edgebc_runner(None, budget["edgebc"])),
                      ("highway-env highway-v0", lambda: highway_runner("highway-v0", budget["highway-v0"])),
                      ("highway-env highway-fast-v0",
                       lambda: highway_runner("highway-fast-v0", budget["highway-fast-v0"]))):
        runners[key], config[key] = make()
    md = metadrive_status(args.metadrive_python)
    if md is None:
        runners["metadrive"], config["metadrive"] = metadrive_runner(budget["metadrive"])
    tot = {k: [0.0, 0.0, 0, 0.0, 0.0] for k in runners}
    load = [os.getloadavg()[0]]
    for _ in range(rounds):
        for key, run in runners.items():
            for i, x in enumerate(_timed(run)):
                tot[key][i] += x
        load.append(os.getloadavg()[0])
    sims = {}
    for key, (wall, cpu, steps, frames, sim_s) in tot.items():
        sims[key] = {"policy_steps": steps, "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
                     "steps_per_s_per_worker": round(steps / wall, 1),
                     "steps_per_cpu_s": round(steps / cpu, 1),
                     "frames_per_s": round(frames / wall, 1), "real_time_factor": round(sim_s / wall, 1),
                     "simulated_s_per_cpu_s": round(sim_s / cpu, 1),
                     "includes": INCLUDES[key.split()[0]], "config": config[key]}
    result = {"quick": args.quick, "rounds": rounds, "simulators": sims,
              "metadrive": "measured" if md is None else f"not measured: {md}",
              "loadavg_1m_during": {"min": min(load), "max": max(load)},
              "not_like_for_like": [
                  "edgebc renders a path image and runs the expert every step; the peers here render nothing",
                  "edgebc steps a jointed rigid body in PyBullet 12 times a step; highway-env moves point-mass "
                  "bicycles kinematically in 2-D",
                  "highway-env's policy step is 1 s of simulated time (default policy_frequency 1), edgebc's 0.1 s:"
                  " compare the real-time factor and frames/s as well as steps/s"]}
    write_result("peers", result)
    if not args.quick:
        lines = ["# Peers side by side (`python -m bench.bench_peers`)", "",
                 f"Same host, same run, {rounds} alternating rounds; 1-min load {min(load):.1f}-{max(load):.1f} on "
                 f"{os.cpu_count()} cores (shared).", "",
                 "| simulator | steps/s per worker | steps per CPU-s | frames/s | real-time factor | "
                 "simulated s per CPU-s |", "|---|---:|---:|---:|---:|---:|"]
        lines += [f"| {k} | {s['steps_per_s_per_worker']} | {s['steps_per_cpu_s']} | {s['frames_per_s']} | "
                  f"{s['real_time_factor']} | {s['simulated_s_per_cpu_s']} |" for k, s in sims.items()]
        lines += ["", f"MetaDrive: {result['metadrive']}.", "", "What one step includes:", ""]
        lines += [f"- **{k}**: {v}" for k, v in INCLUDES.items()]
        lines += ["", "Not like for like:", ""] + [f"- {x}" for x in result["not_like_for_like"]]
        atomic_write_text(RESULTS / "peers.md", "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
