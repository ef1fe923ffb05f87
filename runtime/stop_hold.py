"""A stop held past the policy's last ``stop``: the yield memory a one-frame policy cannot have, kept beside it.

``StopHold(policy)`` wraps any ``Policy`` (or ``filter()`` takes a Decision from any source). Each call it takes the
scooter's speed and the frame's time: while the policy says ``stop`` it passes that on; when the policy lets go, it
keeps answering ``stop`` for ``hold_s`` seconds after the policy last said it, as long as the scooter is not slower
than ``creep_speed_mps``. Below that speed it lets go at once, so a scooter standing at a stop line, a red light or
beside a walker who never crosses drives on when the policy says so.

Why on the device, not in the weights: on perceived tracks the yielding decision flickers (stop, go, go, stop), a
camera track's velocity being noise-dominated, and each ``go`` speeds the scooter on while its rider-limited brake
needs about 0.7 s to bite. Held for 1 s above 1.5 m/s, the expert's rule on those tracks went from 88.3 % to
95.8 % success on the 120-episode perceived suite with no walker hit; a stateless bundle trained on the held
rule's labels could not learn the hold from one frame (83.9 % held-out accuracy, 12 episodes blocked). The
defaults are the same figures as that rule's (``HOLD_S``, ``CREEP_SPEED_MPS``). A hold at every speed is worse:
held at rest, the next stop renews it and the scooter stands for good.

``Decision.intervened`` is True on the steps the hold changed. Plain floats, no numpy: one comparison per call.

A bundle exported with ``edge-export --stop-hold`` names its hold in the manifest's ``stop_hold`` section, and
``bundle_stop_hold(policy)`` builds it, so a device runs the hold the bundle was judged with.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

from .actions import ACTIONS, Action
from .decision import Decision
from .stop_hold_config import (  # noqa: F401 (the hold's settings, re-exported where users look for them)
    CREEP_SPEED_MPS,
    FIX,
    HOLD_S,
    MAX_CREEP_SPEED_MPS,
    MAX_HOLD_S,
    StopHoldConfig,
    StopHoldError,
    check_settings,
)

if TYPE_CHECKING:
    from .policy import Policy

STOP = int(Action.STOP)
def still_held(t: float, last_t: float, speed: float, hold_s: float, creep_speed_mps: float) -> bool:
    """Whether a stop last asked for at ``last_t`` still holds at ``t`` with the scooter at ``speed``: the rule
    of this hold and of the simulator's perceived rule (``simharness.drivers.yielding.YieldHold``). The tolerance
    keeps a hold of exactly N control periods N steps long despite float sums of the clock."""
    return not (t - last_t > hold_s + 1e-9 or speed < creep_speed_mps)


class StopHold:
    """Any ``Policy`` with its ``stop`` held: ``act(image, speed=..., t=...)`` returns the policy's Decision, or
    ``stop`` with ``intervened=True`` within ``hold_s`` of its last ``stop`` while not slower than the creep speed.

    Counters for reports: ``held_frames`` (steps it turned into ``stop``) and ``holds`` (stops of the policy whose
    hold changed at least one step).
    """

    def __init__(self, policy: "Policy | None" = None, hold_s: float = HOLD_S,
                 creep_speed_mps: float = CREEP_SPEED_MPS):
        self.policy = policy
        self.hold_s, self.creep_speed_mps = check_settings(hold_s, creep_speed_mps)
        self.name = getattr(policy, "name", "policy")
        self.reset()

    def reset(self) -> None:
        """Start a new drive: nothing held, the counters at zero."""
        self._last_stop_t = -math.inf
        self._counted = False
        self.holds = 0
        self.held_frames = 0

    def act(self, image, *, speed: float, t: float, **kw) -> Decision:
        """The wrapped policy's decision for ``image`` at time ``t`` (s), its stop held as above."""
        return self.filter(self.policy.act(image, **kw), speed, t)

    def filter(self, decision: Decision, speed: float, t: float) -> Decision:
        """Pass ``decision`` (from any source), made at time ``t`` (s, any monotonic clock), through the hold."""
        if decision.action_id == STOP:
            self._last_stop_t, self._counted = t, False
            return decision
        if not still_held(t, self._last_stop_t, speed, self.hold_s, self.creep_speed_mps):
            return decision
        self.held_frames += 1
        if not self._counted:  # one hold per stop of the policy, however many steps it holds
            self._counted = True
            self.holds += 1
        return Decision(ACTIONS[STOP], STOP, decision.probs, decision.latency_ms, True)

    def settings(self) -> dict:
        """The hold's settings, as results record them."""
        return {"hold_s": self.hold_s, "creep_speed_mps": self.creep_speed_mps}

    def stats(self) -> dict:
        """This drive's counters, as results record them."""
        return {"holds": self.holds, "held_frames": self.held_frames}


def bundle_stop_hold(policy: "Policy") -> StopHold | None:
    """The hold ``policy``'s bundle manifest names (its ``stop_hold`` section) around ``policy``; None when the
    bundle has none (its stops are meant as the policy says them)."""
    sec = policy.bundle.manifest.stop_hold
    return None if sec is None else StopHold(policy, sec.hold_s, sec.creep_speed_mps)
