"""The rule-based expert: reads the true state and picks one of the four actions.

stop  when the state has an active stop (red light, yellow it can stop for, stop sign not yet
      served, an actor it must yield to) — exactly when the path image shows the stop disc;
left/right when the drawn path, in the image row of the ground 4.5 m ahead, lies more than the
      threshold (about 4 degrees of bearing) left or right of the image centre;
forward otherwise.
Both rules read what the image shows, pixel for pixel (the steering cue is measured on the drawn
path, and the threshold sits a quarter pixel away from any value it can take), so the labels are
a function of the image alone, without hysteresis or sub-pixel ties.
"""
from __future__ import annotations

import math
from typing import Protocol, Sequence

from edgebc.runtime.actions import Action


class DrivingState(Protocol):
    """What the expert reads of the true state (``edgebc.simharness.env.DrivingState`` has it)."""

    x: float
    y: float
    yaw: float
    waypoints: Sequence[tuple[float, float]]
    active_stop: object | None
    path_offset_px: float | None
    steer_threshold_px: float

HEADING_THRESHOLD_DEG = 4.0
LOOKAHEAD_INDEX = 3  # waypoint 3 of the local planner: 4.5 m ahead at 1.5 m spacing


def heading_error(state: DrivingState) -> float:
    """Bearing (rad, + = left) of the look-ahead waypoint in the scooter's frame."""
    wx, wy = state.waypoints[min(LOOKAHEAD_INDEX, len(state.waypoints) - 1)]
    dx, dy = wx - state.x, wy - state.y
    c, s = math.cos(state.yaw), math.sin(state.yaw)
    return math.atan2(-dx * s + dy * c, dx * c + dy * s)


class Expert:
    """``Expert().act(state)`` -> the action id for a true driving state."""

    def __init__(self, threshold_deg: float = HEADING_THRESHOLD_DEG):
        self.threshold = math.radians(threshold_deg)

    def act(self, state: DrivingState) -> int:
        if state.active_stop is not None:
            return int(Action.STOP)
        if state.path_offset_px is not None:
            off, thr = state.path_offset_px, state.steer_threshold_px
            return int(Action.LEFT if off < -thr else Action.RIGHT if off > thr else Action.FORWARD)
        err = heading_error(state)  # the path is out of view: steer by geometry
        if err > self.threshold:
            return int(Action.LEFT)
        if err < -self.threshold:
            return int(Action.RIGHT)
        return int(Action.FORWARD)


def label_from_image(image, renderer) -> int | None:
    """The expert's label recomputed from a path image alone (None if the path is out of view):
    the check that every label in a dataset is explained by its image."""

    from edgebc.runtime.imagespec import STOP_VALUE

    if (image == STOP_VALUE).any():
        return int(Action.STOP)
    off = renderer.path_offset(image)
    if off is None:
        return None
    thr = renderer.steer_threshold_px(deg=HEADING_THRESHOLD_DEG)
    return int(Action.LEFT if off < -thr else Action.RIGHT if off > thr else Action.FORWARD)
