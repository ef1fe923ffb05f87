"""``DrivingEnv``: the town as a gymnasium environment — path image in, discrete action out.

One control step (10 Hz by default) runs ``PHYSICS_HZ / control_hz`` PyBullet substeps. An action
takes effect ``action_latency_s`` after it is given (until then the previous one is held; longer
latencies queue), so a slow policy pays for its slowness in closed loop. Infractions:
red light = crossing a stop line while its light is red; stop sign = crossing its stop line without
having been below 0.1 m/s within 4 m before it. Collisions come from PyBullet contact points,
off-road from the road geometry. ``info["crossings"]`` lists every controlled stop line crossed in
the step, violated or not, so compliance can be judged per approach. The same town, route and
actions give identical infos.

Yielding to actors (``yield_cue``). ``oracle``: the planner predicts every actor from its true pose and
velocity (``drivers.yielding``) and the stop disc marks where to stop for it: a planner with perfect perception,
so a policy that only reads "disc -> stop" yields perfectly. ``perceived``: the disc marks only the map's stops
(lights, stop signs); actors reach the image only through the scooter's own ``perception`` (detector and
tracker, ``world.perception``), drawn as the tracks layer when the image spec asks for it. In both modes the
label (``info["expert_action"]``) is the expert's decision on the true state, actor stops included (the
privileged teacher of "Learning by Cheating", Chen et al. 2019); in ``perceived`` mode a ``stop`` label for an
actor is therefore no function of the image alone (``info["stop"] == "actor"`` says which frames those are).
``perceived_expert_action()`` applies the same rule to the perceived tracks instead: what a policy could reach
with this perception.

Perturbations (``localization``, ``dynamics``) are drawn from the episode's own seed: under a
localization error the path image is drawn from the estimated pose (and a second planner projects
that pose), while judging, the expert's decision and ``info`` keep the true pose.
"""
from __future__ import annotations

import dataclasses
import math
import os
import time
from collections import deque
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from edgebc.runtime.actions import NUM_ACTIONS
from edgebc.runtime.imagespec import ImageSpec

from .drivers.expert import HEADING_THRESHOLD_DEG, Expert
from .drivers.yielding import YieldHold, actor_conflict
from .errors import SimError
from .world.actors import Traffic, TrafficDensity, route_junctions, scooter_claims
from .world.controls import ControlTarget, controls_for
from .world.dynamics import DRY_FRICTION, DynamicsSpec
from .world.kinematics import behind
from .world.layout import TownLayout
from .world.localization import LocalizationSpec, Localizer, lane_map
from .world.perception import DEFAULT_PERCEPTION, PERCEPTION_PRESETS, Perception, PerceptionSpec
from .world.physics import GROUND_FRICTION, PHYSICS_HZ, World
from .world.planner import LocalPlanner, Route, RouteStop, plan_route
from .world.render import CameraSpec, PathRenderer
from .world.roads import RoadNetwork
from .world.scooter import ScooterSpec
from .world.sensors import RangeSensors, RangeSensorSpec
from .world.town import generate_town

GOAL_TOLERANCE_M = 2.0
DEVIATION_M = 6.0
BLOCKED_S = 10.0  # no progress this long, with no reason to stop -> blocked
STOP_SIGN_ZONE_M = 4.0
STOP_SPEED = 0.1
#: A stop becomes active (its disc drawn, the expert braking) when the front of the deck is within the
#: scooter's braking distance from its speed now (``ScooterSpec.braking_distance``, ramps included), plus one
#: control period (a stop is seen up to one period late), plus what the scooter covers before a command lands
#: when the loop has an action latency (``_until_command_lands``), plus this margin before the stop point. The
#: scooter then halts 0.8-1.4 m before the line, inside the 4 m stop-sign zone, whatever its speed: the line is met
#: by braking earlier, not harder. Once braking for a stop, it stays active while the scooter moves (the
#: braking distance shrinks as it slows) and, at rest, while it is within ``STOP_HOLD_M`` of the line.
STOP_MARGIN_M = 0.8
STOP_HOLD_M = 3.0
#: Below this speed (m/s) at contact a collision is not the scooter's fault.
AT_REST_SPEED = 0.1
#: Nor is one with a moving actor (faster than REAR_MOVING_SPEED, m/s) whose centre lies behind the scooter, seen
#: from its rear axle (``kinematics.behind``, 150 degrees off its heading): it ran into the scooter from behind.
#: nuPlan's ACTIVE_REAR_COLLISION (nuplan-devkit ``no_ego_at_fault_collisions``, its 0.05 m/s for a stopped
#: track). Without it a car that pulled away into a scooter edging on at 0.2 m/s in front of it was the scooter's
#: fault. A lateral contact stays the scooter's (stricter than nuPlan, which blames the ego there only off its
#: lane): a scooter that noses into a junction answers for what meets its side.
REAR_MOVING_SPEED = 0.05
MIN_ROUTE_M = 40.0
#: A scooter standing still this long (s) gives up its junction claim: it is waiting, most likely for a car,
#: and a car kept waiting on that claim would wait for good (a standoff in which each waits for the other).
CLAIM_LAPSE_S = 1.5
#: With a scenario, routes tried (from the asked-for index on) for one on which it has a place.
SCENARIO_ROUTE_TRIES = 20


@dataclass
class DrivingState:
    """What the expert and the renderer read: the pose, progress along the route, the next waypoints
    (route point under the scooter first) and the stop that is active now, if any."""

    t: float
    x: float
    y: float
    yaw: float
    speed: float
    s: float
    lateral: float
    waypoints: np.ndarray
    active_stop: RouteStop | None
    map_stop: RouteStop | None = None  # the nearest light or stop-sign stop active now (map knowledge)
    path_offset_px: float | None = None  # the steering cue read from the drawn path (see render)
    steer_threshold_px: float = 0.0


class DrivingEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, town: TownLayout | str | os.PathLike | None = None, *, town_seed: int | None = None,
                 image_spec: ImageSpec = ImageSpec(), control_hz: float = 10.0, action_latency_s: float = 0.0,
                 max_time_s: float | None = None, physics_hz: float = PHYSICS_HZ,
                 scooter: ScooterSpec = ScooterSpec(), camera: CameraSpec = CameraSpec(),
                 localization: LocalizationSpec | None = None, dynamics: DynamicsSpec | None = None,
                 range_sensors: RangeSensorSpec | None = None,
                 traffic: TrafficDensity | str | float | None = None, scenario: str | None = None,
                 yield_cue: str | None = None, perception: PerceptionSpec | str | None = None):
        if town is None:
            town = generate_town(town_seed or 0)
        elif not isinstance(town, TownLayout):
            town = TownLayout.load(town)
        if control_hz <= 0 or physics_hz < control_hz:
            raise SimError(f"control_hz must be > 0 and <= physics_hz ({physics_hz}), got {control_hz}")
        if action_latency_s < 0:
            raise SimError(f"action_latency_s must be >= 0, got {action_latency_s}")
        self.town = town
        yield_cue = image_spec.yield_cue if yield_cue is None else yield_cue
        try:  # the rendered spec says what its disc marks
            image_spec = dataclasses.replace(image_spec, yield_cue=yield_cue)
        except ValueError as e:
            raise SimError(str(e)) from None
        self.yield_cue = yield_cue
        if isinstance(perception, str):
            if perception not in PERCEPTION_PRESETS:
                raise SimError(f"unknown perception preset {perception!r} ({', '.join(PERCEPTION_PRESETS)})")
            perception = PERCEPTION_PRESETS[perception]
        if perception is None and (yield_cue == "perceived" or image_spec.tracks):
            perception = PERCEPTION_PRESETS[DEFAULT_PERCEPTION]
        self.perception = None if perception is None else Perception(perception)
        # Route sampling (route_for_index) is seeded by town_seed when given, whatever the layout says; only
        # without one does a generated layout's own seed stand in, so DrivingEnv(generate_town(5)) keeps seed 5.
        self.town_seed = int(town_seed if town_seed is not None else town.params.get("seed", 0))
        self.image_spec = image_spec
        self.control_hz = float(control_hz)
        self.action_latency_s = float(action_latency_s)
        self.max_time_s = max_time_s
        self.scooter_spec = scooter
        self.localization = None if localization is None or localization.is_truth else localization
        self.dynamics = None if dynamics is None or dynamics.is_nominal else dynamics
        self.plant: DynamicsSpec | None = None  # this episode's dynamics (a draw of ``dynamics``)
        self.est_pose: tuple[float, float, float] | None = None
        self._localizer: Localizer | None = None
        self.traffic_density = TrafficDensity.parse(traffic)
        self.scenario_name = None
        if scenario is not None:
            from .world.scenarios import get_scenario

            self.scenario_name = get_scenario(scenario).name
        self.traffic: Traffic | None = None  # this episode's actors (None: no traffic, no scenario)
        self.scenario = None  # this episode's scenario instance
        self.range_sensors = None if range_sensors is None else RangeSensors(range_sensors, scooter)
        self.ranges: list[float] | None = None  # this step's readings (info["ranges"]) when sensors are on
        self.net = RoadNetwork(town)
        self.world = World(town, physics_hz=physics_hz, scooter=scooter)
        self.renderer = PathRenderer(image_spec, camera)
        self.expert = Expert()
        self._yield_hold = YieldHold()  # the perceived rule's held yield (perceived_stop)
        self._lookahead_row = self.renderer.lookahead_row()
        self._steer_thr = self.renderer.steer_threshold_px(deg=HEADING_THRESHOLD_DEG)
        self.substeps = max(1, int(round(physics_hz / control_hz)))
        self.dt = 1.0 / physics_hz
        self.observation_space = gym.spaces.Box(0, 255, image_spec.shape, np.uint8)
        self.action_space = gym.spaces.Discrete(NUM_ACTIONS)
        self._lights = {t.id: t for t in town.traffic_lights}
        lines = self.net.stop_lines
        self._stop_line_xy = np.array([[ln.x, ln.y] for ln in lines]).reshape(-1, 2)
        self._stop_line_dir = np.array([[math.cos(ln.heading), math.sin(ln.heading)] for ln in lines]).reshape(-1, 2)
        self._stop_line_cols = (self._stop_line_xy[:, 0].copy(), self._stop_line_xy[:, 1].copy(),
                                self._stop_line_dir[:, 0].copy(), self._stop_line_dir[:, 1].copy())
        self._stop_line_half_width = np.array([ln.half_width for ln in lines])
        self.route: Route | None = None
        self.state: DrivingState | None = None
        self.last_timing_ms: dict[str, float] = {}

    # ---- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "route" in options:
            a, b = options["route"]
            self.route = plan_route(self.net, a, b)
        elif "route_index" in options:
            self.route = self._scenario_route(int(options["route_index"]))
        else:
            self.route = self.sample_route(self.np_random)
        # Perturbations draw from the episode seed (never from worker order or an earlier episode).
        base = None
        if (self.dynamics is not None or self.localization is not None or self.range_sensors is not None
                or self._has_actors):
            base = seed if seed is not None else int(self.np_random.integers(2**63))
        if self.dynamics is not None:
            self.plant = self.dynamics.sample(np.random.default_rng(np.random.SeedSequence([base, 0xD1A])))
            self.world.spec = self.plant.scooter(self.scooter_spec)
            self.world.ground_friction = GROUND_FRICTION * self.plant.friction / DRY_FRICTION
        self.world.rebuild()
        if self.plant is not None:
            self.world.scooter.accel_factor = self.plant.accel_factor(self.scooter_spec)
            self.world.scooter.brake_factor = self.plant.brake_factor(self.scooter_spec)
        r = self.route
        x0, y0 = r.start
        yaw0 = r.heading_at(0.0)
        self.world.scooter.place(float(x0), float(y0), yaw0)
        self._start_actors(base, (float(x0), float(y0)))
        # past a parked car the controller slows: a walker may step out from behind it (planner.CAUTION_SPEED)
        parked = [*self.town.obstacles, *(self.traffic.statics if self.traffic is not None else ())]
        self.route = r = r.with_caution(parked)
        self.planner = LocalPlanner(r, self.image_spec.n_waypoints)
        if self.perception is not None:
            self.perception.reset(np.random.default_rng(np.random.SeedSequence([base, 0x9E5])))
        self.t = 0.0
        self._applied = 0
        self._target: ControlTarget | None = None
        self._pending: deque[tuple[float, int]] = deque()
        self._touching: dict[int, str] = {}
        self._tracked_since: dict[int, float] = {}  # actor id -> when its present unbroken run of reports began
        self.progress = 0.0
        self._last_progress = (0.0, 0.0)  # (time, progress) of the last real advance
        self._served = np.zeros(len(self._stop_line_xy), bool)
        self._commit: dict[int, str] = {}  # route-stop index -> "stop"|"go" decided at yellow
        self._braking: set[int] = set()  # route-stop indices the scooter has begun braking for
        self._yield_hold.reset()
        self._front_long = self._stop_line_long(*self.world.scooter.state()[:3])[0]
        # timeout scaled to the route: an average of 1.5 m/s plus a minute, room for every red light
        self._limit = self.max_time_s if self.max_time_s is not None else 60.0 + r.length_m / 1.5
        self.termination = None
        self.state = self._observe()
        if self.localization is not None:
            st = self.state
            if self._localizer is None or self._localizer.spec != self.localization:  # the lane index is built once
                lanes = lane_map(self.net) if self.localization.map_matched else None
                self._localizer = Localizer(self.localization, lanes)
            self._est_planner = LocalPlanner(r, self.image_spec.n_waypoints)
            self._prev_yaw = st.yaw
            rng = np.random.default_rng(np.random.SeedSequence([base, 0x10C]))
            self.est_pose = self._localizer.reset(rng, self.t, st.x, st.y, st.yaw)
        if self.range_sensors is not None:
            self.range_sensors.reset(np.random.default_rng(np.random.SeedSequence([base, 0x5E5])))
            self.ranges = self.range_sensors.read(self.world, self.state.x, self.state.y, self.state.yaw)
        obs = self._render()
        return obs, self._info([])

    def step(self, action):
        if self.state is None:
            raise SimError("call reset() before step()")
        action = int(action)
        if not 0 <= action < NUM_ACTIONS:
            raise SimError(f"action {action} is outside 0..{NUM_ACTIONS - 1}")
        t0 = self.t
        self._pending.append((t0 + self.action_latency_s, action))
        sc = self.world.scooter
        speed_now = self.state.speed
        limit = self.planner.speed_limit()
        clock = time.perf_counter
        c0 = clock()
        tr = self.traffic
        if tr is not None:
            self._begin_actor_step(t0)
        for k in range(self.substeps):
            tk = t0 + k * self.dt
            while self._pending and self._pending[0][0] <= tk + 1e-9:
                self._applied = self._pending.popleft()[1]
                self._target = None
            if self._target is None:
                self._target = controls_for(self._applied, speed_now, limit, self.scooter_spec)
                sc.set_steer(self._target.steer)
            if k % 2 == 0:  # motor loop at half the physics rate: same dynamics, half the calls
                tg = self._target
                sc.drive(tg.speed, tg.accel, tg.decel, 2 * self.dt, sc.steer_angle(), tg.jerk)
            if tr is not None:
                tr.substep(k)
            self.world.step_physics()
            if tr is not None:
                tr.after_substep()
        self.t = t0 + self.substeps * self.dt
        c1 = clock()
        prev_progress = self.progress
        events = self._collisions(speed_now)
        x, y, yaw, speed = sc.state()
        line_events, crossings = self._stop_line_events(x, y, yaw, speed)
        events += line_events
        self.state = self._observe(x, y, yaw, speed)
        if self.range_sensors is not None:  # the true pose: the beams are on the real scooter
            self.ranges = self.range_sensors.read(self.world, x, y, yaw)
        if self.localization is not None:
            yaw_rate = math.remainder(yaw - self._prev_yaw, 2 * math.pi) / (self.t - t0)  # what the IMU's gyro sees
            self._prev_yaw = yaw
            self.est_pose = self._localizer.update(self.t, x, y, yaw, speed, yaw_rate)
        c2 = clock()
        obs = self._render()
        c3 = clock()
        # wall time per part of this step (not in info: infos must be identical run to run)
        self.last_timing_ms = {"physics": 1e3 * (c1 - c0), "world": 1e3 * (c2 - c1), "render": 1e3 * (c3 - c2)}
        term = self._termination()
        self.termination = term
        reward = (self.progress - prev_progress) - 10.0 * len(events)
        terminated = term in ("goal", "deviation", "blocked")
        truncated = term == "timeout"
        return obs, float(reward), terminated, truncated, self._info(events, crossings)

    def close(self):
        self.world.close()

    # ---- routes ----------------------------------------------------------------------------
    def sample_route(self, rng: np.random.Generator, min_length: float = MIN_ROUTE_M) -> Route:
        """A random route between two points on free lanes, at least ``min_length`` apart in a straight line."""
        a, b = self.sample_endpoints(rng, min_length)
        return plan_route(self.net, a, b)

    def sample_endpoints(
        self, rng: np.random.Generator, min_length: float = MIN_ROUTE_M
    ) -> tuple[np.ndarray, np.ndarray]:
        lanes = [lane for lane in self.net.lanes if not lane.blocked and lane.length > 8]
        for _ in range(200):
            pa, pb = (self._lane_point(lanes[int(rng.integers(len(lanes)))], rng) for _ in range(2))
            if np.hypot(*(pa - pb)) >= min_length:
                return pa, pb
        raise SimError(f"could not find two points {min_length} m apart in this town")

    def route_for_index(self, k: int) -> Route:
        """Route ``k`` of this town: pairs (2j, 2j+1) are A->B and B->A of the same two points."""
        rng = np.random.default_rng(np.random.SeedSequence([self.town_seed, k // 2, 0x5EED]))
        a, b = self.sample_endpoints(rng)
        return plan_route(self.net, *((a, b) if k % 2 == 0 else (b, a)))

    @staticmethod
    def _lane_point(lane, rng) -> np.ndarray:
        s = float(rng.uniform(3.0, lane.length - 3.0))
        return np.array([np.interp(s, lane.cum, lane.points[:, 0]), np.interp(s, lane.cum, lane.points[:, 1])])

    # ---- internals -------------------------------------------------------------------------
    def _observe(self, x=None, y=None, yaw=None, speed=None) -> DrivingState:
        if x is None:
            x, y, yaw, speed = self.world.scooter.state()
        s, lat = self.planner.project(x, y)
        self.progress = max(self.progress, s)
        wps = self.planner.waypoints(s)
        self._pose_now = (x, y, yaw)
        stop = map_stop = self._active_stop(s, speed)
        if self.traffic is not None:
            if self.perception is not None:
                self.perception.update(self.world, self.traffic, x, y, yaw, 1.0 / self.control_hz)
                now = {tr.id for tr in self.perception.reported}
                self._tracked_since = {k: self._tracked_since.get(k, self.t) for k in now}
            yield_stop = self._actor_stop(s, speed)
            if yield_stop is not None and (stop is None or yield_stop.s < stop.s):
                stop = yield_stop
        return DrivingState(self.t, x, y, yaw, speed, s, lat, wps, stop, map_stop)

    def stop_reach_m(self, speed: float) -> float:
        """How far before a stop point a stop must become active for the nominal scooter to halt short of it."""
        ahead, speed, accel = self._until_command_lands(speed)
        braking = self.scooter_spec.braking_distance(speed, accel)
        return ahead + braking + speed / self.control_hz + STOP_MARGIN_M

    def _until_command_lands(self, speed: float) -> tuple[float, float, float]:
        """(metres covered, speed, acceleration) by the time a command given now lands, ``action_latency_s``
        later: until then the scooter goes on under the command in force (a planner that knows its device's
        latency plans its stops with it). Nothing changes without latency, so that world is the same to the bit."""
        lat = self.action_latency_s
        if lat <= 0.0:
            return 0.0, speed, self.world.scooter.a_cmd
        spec = self.scooter_spec
        a0 = max(self.world.scooter.a_cmd, 0.0)
        # The worst case for a stop: the command in force keeps ramping the motor up (at its jerk, else a step).
        a1 = spec.max_accel if spec.service_jerk is None else min(spec.max_accel, a0 + spec.service_jerk * lat)
        return speed * lat + (2.0 * a0 + a1) * lat * lat / 6.0, speed + 0.5 * (a0 + a1) * lat, a1

    def _active_stop(self, s: float, speed: float) -> RouteStop | None:
        front = s + self.scooter_spec.deck_length / 2
        reach = self.stop_reach_m(speed)
        for i, st in enumerate(self.route.stops):
            ds = st.s - front
            braking = i in self._braking and (speed >= STOP_SPEED or ds <= STOP_HOLD_M)
            if ds > reach and not braking:
                break
            if ds <= 0.0:  # the front is at or over the line: stopping now helps nobody
                self._commit.pop(i, None)
                self._braking.discard(i)
                continue
            if st.kind == "stop_sign":
                if not self._served_for(st):
                    self._braking.add(i)
                    return st
                self._braking.discard(i)
                continue
            light = self._lights[st.ref].state(self.t)
            if light == "green":
                self._commit.pop(i, None)
                self._braking.discard(i)
                continue
            if i not in self._commit:
                # At yellow (or a red first seen in the window) decide once: stop if the rider's brake can make it.
                ahead, v_land, _ = self._until_command_lands(speed)
                need = ahead + self.scooter_spec.braking_distance(v_land) + v_land / self.control_hz + 0.3
                self._commit[i] = "stop" if (light == "red" and ds > 0) or ds > need else "go"
            if self._commit[i] == "stop":
                self._braking.add(i)
                return st
        return None

    def _served_for(self, st: RouteStop) -> bool:
        for j, line in enumerate(self.net.stop_lines):
            if line.kind == "stop_sign" and line.ref == st.ref:
                return bool(self._served[j])
        return True

    def _stop_line_long(self, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        f = self.scooter_spec.deck_length / 2
        lx, ly, ux, uy = self._stop_line_cols  # columns: the same arithmetic as on (N, 2) arrays, fewer calls
        dx, dy = (x + f * math.cos(yaw)) - lx, (y + f * math.sin(yaw)) - ly
        return dx * ux + dy * uy, dx * -uy + dy * ux

    def _stop_line_events(self, x, y, yaw, speed) -> tuple[list[dict], list[dict]]:
        """Infractions at controlled stop lines this step, and every crossing of one (an approach driven
        through, violated or not): the denominators of per-approach compliance."""
        if not len(self._stop_line_xy):
            return [], []
        long, lat = self._stop_line_long(x, y, yaw)
        in_lane = np.abs(lat) <= self._stop_line_half_width + 0.5
        zone = in_lane & (long >= -STOP_SIGN_ZONE_M) & (long <= 0.0)
        if speed < STOP_SPEED:
            self._served |= zone
        crossed = np.flatnonzero(in_lane & (self._front_long < 0.0) & (long >= 0.0))
        self._front_long = long
        events, crossings = [], []
        for j in crossed:
            line = self.net.stop_lines[j]
            violated = False
            if line.kind == "light" and self._lights[line.ref].state(self.t) == "red":
                events.append({"kind": "red_light", "light": line.ref, "t": self.t, "x": x, "y": y})
                violated = True
            elif line.kind == "stop_sign":
                if not self._served[j]:
                    events.append({"kind": "stop_sign", "sign": line.ref, "t": self.t, "x": x, "y": y})
                    violated = True
                self._served[j] = False
            crossings.append({"control": line.kind, "ref": line.ref, "violated": violated, "t": self.t})
        return events, crossings

    def _collisions(self, speed_before: float) -> list[dict]:
        """New contacts of this step, by class, each with the scooter's speed at contact (for an actor: just
        before its first touching substep; for a static body: at the start of the step) and whether the
        scooter was moving then and was not run into from behind (at fault; ``rear`` True: it was run into). With
        a perception model, a collision with an actor records ``tracked_s``: for how long (s) before the contact
        the scooter's perception had reported that actor without a break (0.0: it was not reported in the last
        frame the driver saw, never seen or lost), which tells a collision the sensors could not have warned of
        from one the driver was warned of and ignored."""
        now = self.world.touching()
        tr = self.traffic
        if tr is not None:
            now = now | {b: self.world.kind_of[b] for b in tr.touched}
        x, y, yaw, _ = self.world.scooter.state()
        events = []
        for body, kind in now.items():
            if body in self._touching:
                continue
            actor = tr.actor_of_body.get(body) if tr is not None else None
            speed = tr.contact_speed.get(body, speed_before) if tr is not None else speed_before
            rear = actor is not None and self._from_behind(actor, x, y, yaw)
            event = {"kind": "collision", "with": kind, "t": self.t, "x": x, "y": y, "speed": round(abs(speed), 3),
                     "at_fault": bool(abs(speed) >= AT_REST_SPEED and not rear), "actor": actor}
            if rear:
                event["rear"] = True
            if actor is not None and self.perception is not None:
                since = self._tracked_since.get(actor)
                event["tracked_s"] = 0.0 if since is None else round(self.t - since, 3)
            events.append(event)
        self._touching = now
        return events

    def _from_behind(self, actor: int, x: float, y: float, yaw: float) -> bool:
        """Whether actor ``actor`` is moving and lies behind the scooter at (x, y, yaw) (its deck centre), seen
        from the rear axle: a collision with it is a rear-end, not the scooter's fault."""
        tr = self.traffic
        if tr.actors[actor].v <= REAR_MOVING_SPEED:
            return False
        c, si = math.cos(yaw), math.sin(yaw)
        half = self.scooter_spec.wheelbase / 2  # deck centre to rear axle
        return bool(behind(tr.poses[actor, 0] - (x - half * c), tr.poses[actor, 1] - (y - half * si), c, si))

    # ---- actors and scenarios ---------------------------------------------------------------
    @property
    def _has_actors(self) -> bool:
        return not self.traffic_density.empty or self.scenario_name is not None

    def _scenario_route(self, k: int) -> Route:
        """Route ``k``, or with a scenario the first of routes k, k + 2 * 10007, ... (same direction parity) on
        which the scenario has a place: a function of ``k`` alone, so every worker drives the same routes."""
        route = self.route_for_index(k)
        if self.scenario_name is None:
            return route
        from .world.scenarios import get_scenario

        sc = get_scenario(self.scenario_name)
        for j in range(SCENARIO_ROUTE_TRIES):
            cand = route if j == 0 else self.route_for_index(k + 2 * 10007 * j)
            if sc.applies(self, cand):
                return cand
        return route

    def _start_actors(self, base: int | None, start_xy: tuple[float, float]) -> None:
        self.traffic = self.scenario = None
        if not self._has_actors:
            return
        rng = np.random.default_rng(np.random.SeedSequence([base, 0xAC7]))
        self.traffic = Traffic(self.world, self.net, self._lights, rng)
        self._route_junctions = route_junctions(self.net, self.route)
        self._still_s = 0.0  # how long the scooter has stood still (its junction claim lapses, CLAIM_LAPSE_S)
        if self.scenario_name is not None:
            from .world.scenarios import get_scenario

            self.scenario = get_scenario(self.scenario_name).place(self, np.random.default_rng(
                np.random.SeedSequence([base, 0x5CE])))
        self.traffic.spawn(self.traffic_density, start_xy)

    def _begin_actor_step(self, t0: float) -> None:
        st = self.state
        half = self.scooter_spec.deck_length / 2
        if self.scenario is not None:
            self.scenario.update(self, t0)
        self._still_s = self._still_s + self.substeps * self.dt if st.speed < STOP_SPEED else 0.0
        claims = (set() if self._still_s >= CLAIM_LAPSE_S else
                  scooter_claims(self._route_junctions, st.s + half, st.s - half, st.speed))
        self.traffic.begin_step(t0, self.substeps * self.dt, self.substeps, (st.x, st.y, st.yaw, st.speed), claims)

    def _actor_stop(self, s: float, speed: float, circles=None) -> RouteStop | None:
        """The stop the yielding rule asks for, on the true actors (or on ``circles``, e.g. perceived tracks)."""
        tr = self.traffic
        if tr is None:
            return None
        sp = self.scooter_spec
        circles = tr.circles() if circles is None else circles
        found = actor_conflict(self.route, s + sp.deck_length / 2, *self._pose_now, speed, circles,
                               v_max=min(sp.top_speed, self.planner.speed_limit()), accel=sp.max_accel,
                               deck_length=sp.deck_length, half_width=sp.deck_width / 2)
        if found is None:
            return None
        s_stop, actor = found
        px, py = self.route.point_at(s_stop)
        return RouteStop(float(s_stop), "actor", actor, float(px), float(py))

    def _render(self) -> np.ndarray:
        """Draw the observation and read the expert's steering cue off the path before the disc covers it."""
        st, r = self.state, self.renderer
        feet = self.traffic.footprints() if self.image_spec.actors and self.traffic is not None else ()
        tracks = self.perception.reported if self.image_spec.tracks and self.perception is not None else ()
        img = r.render_path(st.x, st.y, st.yaw, st.waypoints, feet, tracks, st.speed)
        st.path_offset_px = r.path_offset(img, self._lookahead_row)
        st.steer_threshold_px = self._steer_thr
        x, y, yaw = st.x, st.y, st.yaw
        if self.localization is not None:
            # The observation comes from the estimated pose; the expert's cue above stays on the true one.
            x, y, yaw = self.est_pose
            s_est, _ = self._est_planner.project(x, y)
            img = r.render_path(x, y, yaw, self._est_planner.waypoints(s_est), feet, tracks, st.speed)
        shown = st.active_stop if self.yield_cue == "oracle" else st.map_stop
        if shown is not None:
            r.draw_stop(img, x, y, yaw, (shown.x, shown.y))
        return img

    def _termination(self) -> str | None:
        st, r = self.state, self.route
        if r.length_m - st.s <= GOAL_TOLERANCE_M or np.hypot(st.x - r.goal[0], st.y - r.goal[1]) <= GOAL_TOLERANCE_M:
            return "goal"
        if abs(st.lateral) > DEVIATION_M:
            return "deviation"
        t_p, p_p = self._last_progress
        if self.progress > p_p + 0.5 or st.active_stop is not None:
            self._last_progress = (self.t, self.progress)
        elif self.t - t_p > BLOCKED_S:
            return "blocked"
        if self.t >= self._limit - 1e-9:
            return "timeout"
        return None

    def _info(self, events: list[dict], crossings: list[dict] = ()) -> dict:
        st, r = self.state, self.route
        return {
            "t": self.t,
            "x": st.x,
            "y": st.y,
            "yaw": st.yaw,
            "speed": st.speed,
            "progress_m": self.progress,
            "route_length_m": r.length_m,
            "completion": float(min(1.0, self.progress / max(r.length_m, 1e-9))),
            "lateral_dev_m": abs(st.lateral),
            "off_road": not self.net.on_road(st.x, st.y),
            "expert_action": self.expert.act(st),
            "applied_action": self._applied,
            "stop": None if st.active_stop is None else st.active_stop.kind,
            "speed_limit_kmh": round(3.6 * self.planner.limit_in_force(st.x, st.y), 3),  # the road's, or a slow zone's
            "events": events,
            "crossings": list(crossings),  # controlled stop lines crossed this step (light / stop_sign)
            "termination": self.termination,
            "time_limit_s": self._limit,
            "actors": self.traffic.infos() if self.traffic is not None else [],
            "footprint_m": [self.scooter_spec.deck_length, self.scooter_spec.deck_width],
            "scenario": self.scenario_name,
            "yield_cue": self.yield_cue,
            **({"tracks": self.perception.infos()} if self.perception is not None else {}),
            **({"scenario_status": self.scenario.status} if self.scenario is not None else {}),
            **({"pose_error_m": self.pose_error_m()} if self.localization is not None else {}),
            **({"ranges": list(self.ranges)} if self.range_sensors is not None else {}),
        }

    def pose_error_m(self) -> float:
        """Distance between the estimated and the true position now (0 without a localization model)."""
        if self.est_pose is None or self.localization is None:
            return 0.0
        return float(math.hypot(self.est_pose[0] - self.state.x, self.est_pose[1] - self.state.y))

    def expert_action(self) -> int:
        """What the expert would do in the current state."""
        return self.expert.act(self.state)

    def perceived_stop(self, hold: bool = False) -> RouteStop | None:
        """The stop the expert's rule asks for on what the scooter perceives: the map's stop or the yielding
        rule on the perceived tracks, whichever is nearer (the map's alone without a perception model). With
        ``hold`` (``--expert-sees tracks-held``) the rule's yield is held past its last conflict while faster
        than a creep (``yielding.YieldHold``); call it every step then, as the hold remembers."""
        st = self.state
        stop = st.map_stop
        if self.perception is not None and self.traffic is not None:
            ys = self._actor_stop(st.s, st.speed, self.perception.circles())
            if hold:
                ys = self._yield_hold.update(self.t, ys, st.speed)
            if ys is not None and (stop is None or ys.s < stop.s):
                stop = ys
        return stop

    def perceived_expert_action(self, hold: bool = False) -> int:
        """The expert's rule on the perceived tracks instead of the true actors: the perception upper bound."""
        return self.perceived_decision(hold)[0]

    def perceived_decision(self, hold: bool = False) -> tuple[int, RouteStop | None]:
        """``perceived_expert_action()`` and the stop it acted on (``perceived_stop()``), the rule run once."""
        stop = self.perceived_stop(hold)
        return self.expert.act(dataclasses.replace(self.state, active_stop=stop)), stop
