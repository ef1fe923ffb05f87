"""The one mapping from a discrete action to scooter control targets, shared by the expert and every learned policy.

forward: straight, speed up (<= max_accel) to the top speed or the limit in force, whichever is lower. The
limit is applied here, below any driver, as a scooter's firmware applies a geofenced slow zone's limit: a
policy's "forward" means "as fast as allowed here", so it needs no image cue for the limit.
left/right: steer by the largest angle that keeps lateral acceleration under the cap at the current
speed (full lock when slow), and settle to the turning speed.
stop: straight, brake to a standstill at the rider's firm stop (``brake_decel``, ramped at ``brake_jerk``).
Every change of speed follows the jerk-limited profile: a stop line is met by braking earlier (the env
shows the stop from the braking distance on), never harder.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from edgebc.runtime.actions import Action

from .scooter import ScooterSpec

#: Below the top speed, a limit is held 2 % under, as speed governors hold: the wheels track their motors to
#: about 1e-4 km/h above the command, which a strict over-speed check would otherwise count.
LIMIT_HOLD = 0.98


@dataclass(frozen=True)
class ControlTarget:
    speed: float  # m/s the wheels ramp toward
    steer: float  # rad, + = left
    accel: float  # m/s^2 allowed when speeding up
    decel: float  # m/s^2 allowed when slowing down
    jerk: float | None = None  # m/s^3 the acceleration may change by (None: a step)


def steer_angle_for(speed: float, spec: ScooterSpec) -> float:
    """Largest steering angle whose turn keeps v^2 * curvature under ``max_lateral_accel``."""
    v2 = max(speed, 0.5) ** 2
    return min(spec.max_steer, math.atan(spec.wheelbase * spec.max_lateral_accel / v2))


def controls_for(action: int, speed: float, speed_limit: float, spec: ScooterSpec = ScooterSpec()) -> ControlTarget:
    """Control targets for ``action`` at the current ``speed`` where ``speed_limit`` (m/s) is in force."""
    vmax = min(spec.top_speed, speed_limit * LIMIT_HOLD)
    a = Action(int(action))
    if a is Action.FORWARD:
        return ControlTarget(vmax, 0.0, spec.max_accel, spec.service_decel, spec.service_jerk)
    if a is Action.STOP:
        return ControlTarget(0.0, 0.0, spec.max_accel, spec.brake_decel, spec.brake_jerk)
    sign = 1.0 if a is Action.LEFT else -1.0
    return ControlTarget(min(spec.turn_speed, vmax), sign * steer_angle_for(speed, spec), spec.max_accel,
                         spec.service_decel, spec.service_jerk)
