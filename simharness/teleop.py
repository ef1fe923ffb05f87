"""A live drive for a teleoperation frontend: one ``DrivingEnv``, the policy, who drives, an e-stop and a recorder.

Not a server: ``edgebc.serve.teleop_ws`` runs one ``DriveSession`` per browser tab at the control rate and
ships what ``step`` returns. Who drives each step:

- the e-stop, while it is on, always (``stop``);
- ``human``: the person's held action, ``stop`` when nothing is held;
- ``policy``: the bundle;
- ``shared``: the bundle, except while the person holds an action: then theirs (human-gated DAgger).

While recording is on, every step the person's own action drove is written as a demonstration (the frame
the action was decided on, and the action) through the recorder it is given: the ``/demonstrations``
recorder, so the dataset is the edge-collect format ``edge-train`` reads.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from edgebc.runtime.actions import ACTIONS, Action

from .env import DrivingEnv
from .errors import SimError
from .judge.report import _town_geometry
from .judge.scoring import dedup_collisions
from .judge.suite import episode_seed
from .world.town import HELD_OUT_TOWN_SEEDS_FROM, generate_town, t_junction

MODES = ("human", "policy", "shared")
#: Built-in hand-made towns a tab may ask for by name instead of a generated town seed.
TOWNS = {"t_junction": t_junction}
RATE_WINDOW = 20  # steps over which the achieved loop rate is averaged


@dataclass(frozen=True)
class DriveSpec:
    """Which town and route a tab drives: a generated town by seed (or a built-in town by name), and a route
    by index in it or by explicit start/goal points (as a suite file pins them)."""

    town_seed: int = HELD_OUT_TOWN_SEEDS_FROM
    town: str | None = None
    route_index: int = 0
    start: tuple[float, float] | None = None
    goal: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.town is not None and self.town not in TOWNS:
            raise SimError(f"unknown town {self.town!r} (expected one of {', '.join(TOWNS)}, or a town_seed)")
        if (self.start is None) != (self.goal is None):
            raise SimError("give both start and goal, or neither")

    @property
    def town_key(self) -> tuple:
        return (self.town, None if self.town else self.town_seed)

    def reset_options(self) -> dict:
        if self.start is not None:
            return {"route": (tuple(self.start), tuple(self.goal))}
        return {"route_index": self.route_index}


class DriveSession:
    """One tab's drive. ``step`` is called from one worker thread at a time (the server's drive loop);
    ``policy_lock`` keeps ``Policy.act`` calls of several sessions sharing one policy apart."""

    def __init__(self, policy, spec: DriveSpec, *, session_id: str, control_hz: float = 10.0, recorder=None,
                 policy_lock: threading.Lock | None = None):
        self.policy = policy
        self.session_id = session_id
        self.control_hz = float(control_hz)
        self.recorder = recorder
        self.policy_lock = policy_lock or threading.Lock()
        self.env: DrivingEnv | None = None
        self.episode = -1
        self.recorded = 0
        self.ready = self.reset(spec)

    # ---- episode ---------------------------------------------------------------------------
    def reset(self, spec: DriveSpec | None = None) -> dict:
        """Start a new episode (a new town only if the spec names another one); returns the ``ready`` message."""
        spec = spec or self.spec
        if self.env is None or spec.town_key != self.spec.town_key:
            town = TOWNS[spec.town]() if spec.town else generate_town(spec.town_seed)
            env = DrivingEnv(town, town_seed=spec.town_seed, image_spec=self.policy.spec,
                             control_hz=self.control_hz)
            if self.env is not None:
                self.env.close()
            self.env = env
        self.spec = spec
        self.episode += 1
        seed = episode_seed(spec.town_seed, spec.route_index)
        self.obs, info = self.env.reset(seed=seed, options=spec.reset_options())
        self.info = info
        self.step_index = 0
        self.events: list[dict] = []
        self.done = False
        self._stamps: deque[float] = deque(maxlen=RATE_WINDOW)
        self.decision = self._decide(self.obs)
        self.geometry = _town_geometry(self.env.town)
        self.ready = {
            "type": "ready",
            "session": self.session_id,
            "episode": self.episode,
            "control_hz": self.control_hz,
            "town": {"seed": spec.town_seed, "name": spec.town, **self.geometry},
            "route": [[round(float(x), 2), round(float(y), 2)] for x, y in self.env.route.waypoints],
            "spec": {"town_seed": spec.town_seed, "town": spec.town, "route_index": spec.route_index,
                     "start": spec.start, "goal": spec.goal},
            "frame": {"shape": list(self.obs.shape), "dtype": "uint8"},
            "recording_available": self.recorder is not None,
        }
        return self.ready

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None

    # ---- one control step -------------------------------------------------------------------
    def _decide(self, obs: np.ndarray):
        with self.policy_lock:
            return self.policy.act(obs)

    def step(self, human: int | None, mode: str, estop: bool, record: bool) -> tuple[dict, bytes]:
        """Apply one control period: choose the action (see the module doc), step the env, record if asked.

        Returns the ``state`` message and the new frame (raw uint8 pixels, row-major). After the episode ends
        the scooter is held where it stopped and the same frame is returned until ``reset``."""
        if mode not in MODES:
            raise SimError(f"unknown mode {mode!r} (expected one of {', '.join(MODES)})")
        self._stamps.append(time.perf_counter())
        d = self.decision  # the policy's answer for the frame on screen, computed when that frame was made
        if estop:
            action, source = int(Action.STOP), "estop"
        elif mode == "policy" or (mode == "shared" and human is None):
            action, source = d.action_id, "policy"
        else:
            action, source = (int(Action.STOP) if human is None else int(human)), "human"
        recorded = False
        if not self.done:
            if record and source == "human" and human is not None and self.recorder is not None:
                self.recorder.add(self.obs, action, session_id=self.session_id, episode_id=f"ep{self.episode}",
                                  step=self.step_index, t=float(self.info["t"]))
                self.recorded += 1
                recorded = True
            self.obs, _r, terminated, truncated, self.info = self.env.step(action)
            self.events.extend(self.info["events"])
            self.step_index += 1
            self.done = bool(terminated or truncated)
            self.decision = self._decide(self.obs)
        return self._state(action, source, mode, estop, recorded, d), self.obs.tobytes()

    def _state(self, action: int, source: str, mode: str, estop: bool, recorded: bool, d) -> dict:
        info, env = self.info, self.env
        kinds = [e["kind"] for e in self.events]
        nxt = self.decision
        return {
            "type": "state",
            "episode": self.episode,
            "step": self.step_index,
            "t": round(float(info["t"]), 3),
            "pose": {"x": round(float(info["x"]), 3), "y": round(float(info["y"]), 3),
                     "yaw": round(float(info["yaw"]), 4)},
            "speed": round(float(info["speed"]), 3),
            "completion": round(float(info["completion"]), 4),
            "progress_m": round(float(info["progress_m"]), 2),
            "route_length_m": round(float(info["route_length_m"]), 2),
            "off_road": bool(info["off_road"]),
            "collisions": len(dedup_collisions(self.events)),
            "infractions": {"red_light": kinds.count("red_light"), "stop_sign": kinds.count("stop_sign")},
            "stop_ahead": info["stop"],
            "lights": [tl.state(env.t) for tl in env.town.traffic_lights],
            "mode": mode,
            "estop": estop,
            "applied": ACTIONS[action],
            "source": source,
            "decided": {"action": d.action, "probs": _probs(d), "latency_ms": round(d.latency_ms, 3)},
            "policy": {"action": nxt.action, "probs": _probs(nxt), "latency_ms": round(nxt.latency_ms, 3)},
            "recorded": recorded,
            "recorded_total": self.recorded,
            "loop_hz": self.loop_hz,
            "done": self.done,
            "termination": info["termination"],
        }

    @property
    def loop_hz(self) -> float | None:
        """Control steps per second actually achieved over the last ``RATE_WINDOW`` steps."""
        s = self._stamps
        if len(s) < 2 or s[-1] <= s[0]:
            return None
        return round((len(s) - 1) / (s[-1] - s[0]), 2)


def _probs(d) -> dict[str, float]:
    return {a: round(float(p), 4) for a, p in zip(ACTIONS, d.probs)}
