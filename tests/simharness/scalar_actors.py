"""The scalar reference for actor motion: the per-actor loops the array kernels of ``world.kinematics`` replace
(leader search and IDM car by car, walkers one by one, advance actor by actor). ``ScalarTraffic``
is a ``Traffic`` that plans, advances and poses its actors this way; tests run it beside the real one."""
from __future__ import annotations

import math

import numpy as np

from edgebc.simharness.world.actors import Traffic
from edgebc.simharness.world.vehicles import LEADER_LATERAL_M, LOOKAHEAD_M
from edgebc.simharness.world.walkers import PED_RADIUS


def car_accel(car, t: float, lights: dict, obstacles: np.ndarray, kinds: list[str], claims: dict,
              scooter_claims: set) -> float:
    """One car's acceleration: free road, every leader within reach, then the rules (stop lines, junctions)."""
    path, p = car.path, car.idm
    if not car.active:
        return 0.0
    if car.forced_decel is not None:
        return -car.forced_decel
    v, half = car.v, car.length / 2
    acc = p.free(v)
    if len(obstacles):
        q, qs = path.sample(car.s, car.s + LOOKAHEAD_M)
    if len(obstacles) and len(q) >= 2:
        for k, ob in enumerate(obstacles):
            d = [math.hypot(ob[0] - qx, ob[1] - qy) for qx, qy in q]
            j = int(np.argmin(d))
            if d[j] >= 2.5 or (kinds[k] == "scooter" and car.ignore_scooter):
                continue
            along = qs[j] - car.s
            if d[j] > LEADER_LATERAL_M[kinds[k]] or along <= 0.3:
                continue
            ii = min(j + 1, len(q) - 1)
            tx, ty = q[ii] - q[max(ii - 1, 0)]
            n = math.hypot(tx, ty) or 1.0
            v_lead = max(0.0, ob[2] * (ob[3] * tx + ob[4] * ty) / n)
            acc = min(acc, p.follow(v, along - half - ob[5], v_lead))
    return car.rules_accel(t, acc, lights, claims, scooter_claims)  # clamped to [-MAX_DECEL, a] there


def in_the_way(walker_pose, xy) -> bool:
    x, y, yaw = walker_pose
    dx, dy = xy[0] - x, xy[1] - y
    c, s = math.cos(yaw), math.sin(yaw)
    along, lateral = dx * c + dy * s, abs(-dx * s + dy * c)
    return 0.0 < along < PED_RADIUS + 1.4 and lateral < PED_RADIUS + 0.9


class ScalarTraffic(Traffic):
    """``Traffic`` with every actor planned, advanced and posed one at a time."""

    def _plan_cars(self, t, cars, obs):
        for a in cars:
            a.path.extend_to(a.s + LOOKAHEAD_M + 10)
        kinds = ["vehicle"] * len(cars) + ["scooter"] + ["pedestrian"] * (len(obs) - len(cars) - 1)
        for i, a in enumerate(cars):
            keep = [k for k in range(len(obs)) if k != i and math.dist(obs[i, :2], obs[k, :2]) < 45.0]
            a.accel = car_accel(a, t, self.lights, obs[keep], [kinds[k] for k in keep], self.claims,
                                self.scooter_claims)

    def _plan_walkers(self, t, dt, peds, movers, scooter_xy, pose, heading):
        for a, row in zip(peds, pose):
            if a.ready(t):
                a.choose_speed(dt, movers, in_the_way(tuple(row), scooter_xy), scooter_xy)

    def _advance(self, dt):
        for a in self.actors:
            if a.kind == "pedestrian":
                a.s = min(a.s + a.v * dt, a.end)
                continue
            if a.hidden or not a.active:
                a.v = 0.0
                continue
            v1 = a.v + a.accel * dt
            if v1 < 0.0:
                ds = a.v * a.v / (2 * -a.accel) if a.accel < 0 else 0.0
                v1 = 0.0
            else:
                ds = (a.v + v1) / 2 * dt
            a.s += ds
            a.v = v1
            if a.end_s is not None and a.s >= a.end_s:
                a.hidden = True
                a.v = 0.0
