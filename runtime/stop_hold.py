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

**The creep test looks ahead** (``lead_s``, ``LEAD_S`` = 0.5 s): it compares the creep speed with the speed the
scooter will have ``lead_s`` from now at its present acceleration (``SpeedAhead``; a falling speed counts as it
is). A stop slows the scooter only after the loop's latency and the brake's ramp; pulling away at 2 m/s^2 the
rider scooter gains 0.87 m/s before its brake bites, so a hold that read the speed as it was let go at 1.4 m/s and
the scooter met the walker it had just stopped for at up to 2.4 m/s. That was the camera bundle's walker contact
at 100 ms (a walker timed by the scooter's arrival steps out as it pulls away, 4.9 m ahead). With the look-ahead,
on the 120-episode perceived suite behind the safety filter and the standoff release, the camera bundle at 100 ms
had 5 episodes at fault instead of 8 and no walker instead of 1 (93.3 % success either way, 3 blocked instead of
1); ``docs/results/perceived-yielding.md``. A manifest section written before it has no ``lead_s`` and holds as
it was judged: the speed as it is.

**A wait must always end: the standoff release** (``standoff_s``, off unless given). A one-frame policy trained on
a flickering teacher stops where its teacher stopped only some of the time: beside a standing walker whose camera
track jitters, or at a junction where a car waits for the scooter while the scooter waits for the car's noisy
track. The teacher's stops there came and went, so it edged on; the policy's argmax says ``stop`` every frame, and
the scooter stands for good. On the perceived suite its ``p(stop)`` on those stalled steps was 0.56-0.97 (median
0.76) against 1.0 on nine in ten of the steps where the privileged expert also stopped. So once the scooter has
stood below the creep speed under an unbroken run of the policy's stops for ``standoff_s`` (a ``go`` of the policy's
own restarts the wait), a stop with ``p(stop) < sure_stop`` is
asked again of the same frame with its tracks layer erased (``imagespec.without_tracks``: the path and the stop
disc stay), and that answer is the step's: the scooter edges on along its path, never faster than the creep speed
(above it the stop stands and the hold holds it), until the policy is sure or the way clears. A sure stop (a red
light's disc, a walker in front) is never released, nor one the policy keeps with the actors erased (a stop line),
and the safety filter, after the hold, still judges every release. (Releasing to the likeliest action other than
``stop`` instead steered at random: beside a 0.93 stop the others' 0.01-0.07 flipped left and right step by step,
and 2 of 120 surround episodes left their route. A clock of standing time, that a ``go`` under 0.3 m/s did not
restart, released into real conflicts: 3 cars at fault against 1.) With a 3 s wait, behind the safety filter on the
120-episode perceived suite, the surround bundle went from 91.7 to 95.8 % success (9 stalls to 4, still 1 car at
fault) and the camera bundle from 92.5 to 93.3 % (2 stalls to 0); ``bench/results/perceived_standoff.md``. The
release needs the frame: ``act()`` has it, and ``filter()``
takes ``clear=``, a callable that returns the policy's decision on the frame without its tracks.

``Decision.intervened`` is True on the steps the hold changed. Plain floats: one comparison per call, and a second
inference only on a step the standoff release considers.

A bundle exported with ``edge-export --stop-hold`` names its hold in the manifest's ``stop_hold`` section, and
``bundle_stop_hold(policy)`` builds it, so a device runs the hold the bundle was judged with.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable

import numpy as np

from .actions import ACTIONS, Action
from .decision import Decision
from .imagespec import without_tracks
from .stop_hold_config import (  # noqa: F401 (the hold's settings, re-exported where users look for them)
    CREEP_SPEED_MPS,
    FIX,
    HOLD_S,
    LEAD_S,
    MAX_CREEP_SPEED_MPS,
    MAX_HOLD_S,
    STANDOFF_S,
    SURE_STOP,
    StopHoldConfig,
    StopHoldError,
    check_lead,
    check_settings,
    check_standoff,
)

if TYPE_CHECKING:
    from .policy import Policy

STOP = int(Action.STOP)
def still_held(t: float, last_t: float, speed: float, hold_s: float, creep_speed_mps: float) -> bool:
    """Whether a stop last asked for at ``last_t`` still holds at ``t`` with the scooter at ``speed``: the rule
    of this hold and of the simulator's perceived rule (``simharness.drivers.yielding.YieldHold``). The tolerance
    keeps a hold of exactly N control periods N steps long despite float sums of the clock."""
    return not (t - last_t > hold_s + 1e-9 or speed < creep_speed_mps)


class SpeedAhead:
    """The speed the hold compares with the creep speed: ``update(speed, t)`` returns ``speed`` plus ``lead_s``
    seconds of the acceleration between the last two distinct times (a falling speed adds nothing). A stop asked
    for now slows the scooter only after the control loop's latency and the brake's ramp, and meanwhile a
    scooter pulling away keeps gaining speed, so the creep test reads the speed it will have when the brake
    bites. Calling it again at the same ``t`` repeats the answer."""

    def __init__(self, lead_s: float = 0.0):
        self.lead_s = lead_s
        self._v, self._t, self._accel = None, -math.inf, 0.0

    def update(self, speed: float, t: float) -> float:
        if t > self._t:
            if self._v is not None:
                self._accel = max(speed - self._v, 0.0) / (t - self._t)
            self._v, self._t = speed, t
        return speed + self._accel * self.lead_s if self.lead_s else speed


class StopHold:
    """Any ``Policy`` with its ``stop`` held: ``act(image, speed=..., t=...)`` returns the policy's Decision, or
    ``stop`` with ``intervened=True`` within ``hold_s`` of its last ``stop`` while not slower than the creep speed.

    Counters for reports: ``held_frames`` (steps it turned into ``stop``), ``holds`` (stops of the policy whose
    hold changed at least one step) and ``released_frames`` (stops the standoff release let go).
    """

    def __init__(self, policy: "Policy | None" = None, hold_s: float = HOLD_S,
                 creep_speed_mps: float = CREEP_SPEED_MPS, standoff_s: float | None = None,
                 sure_stop: float = SURE_STOP, lead_s: float = LEAD_S):
        self.policy = policy
        self.hold_s, self.creep_speed_mps = check_settings(hold_s, creep_speed_mps)
        self.lead_s = check_lead(lead_s)
        self.standoff_s, self.sure_stop = (None, SURE_STOP) if standoff_s is None else check_standoff(standoff_s,
                                                                                                      sure_stop)
        self.name = getattr(policy, "name", "policy")
        self.reset()

    def reset(self) -> None:
        """Start a new drive: nothing held, the counters at zero."""
        self._last_stop_t = -math.inf
        self._counted = False
        self._slow_since = math.inf  # when the present run of the policy's stops below the creep speed began
        self._ahead = SpeedAhead(self.lead_s)
        self.holds = 0
        self.held_frames = 0
        self.released_frames = 0

    def act(self, image, *, speed: float, t: float, **kw) -> Decision:
        """The wrapped policy's decision for ``image`` at time ``t`` (s), its stop held as above."""
        return self.filter(self.policy.act(image, **kw), speed, t, clear=self.clear_frame(self.policy, image, **kw))

    def clear_frame(self, policy: "Policy", image, **kw) -> "Callable[[], Decision] | None":
        """``filter``'s ``clear=`` for ``image``: ``policy``'s decision on it with the tracks layer erased, asked
        only when called; None when the release is off or the policy's image has no tracks layer."""
        if self.standoff_s is None or not policy.spec.tracks:
            return None
        return lambda: policy.act(without_tracks(np.asarray(image)), **kw)

    def filter(self, decision: Decision, speed: float, t: float, *,
               clear: "Callable[[], Decision] | None" = None) -> Decision:
        """Pass ``decision`` (from any source), made at time ``t`` (s, any monotonic clock), through the hold;
        ``clear``: the policy's decision on the same frame without its tracks layer, for the standoff release
        (without it nothing is released)."""
        ahead = self._ahead.update(speed, t)
        if decision.action_id == STOP:
            if speed >= self.creep_speed_mps:
                self._slow_since = math.inf
            elif self._slow_since == math.inf:
                self._slow_since = t
            if clear is not None and self._released(decision, t):
                go = clear().action_id
                if go != STOP:
                    self.released_frames += 1
                    return Decision(ACTIONS[go], go, decision.probs, decision.latency_ms, True)
            self._last_stop_t, self._counted = t, False
            return decision
        self._slow_since = math.inf
        if not still_held(t, self._last_stop_t, ahead, self.hold_s, self.creep_speed_mps):
            return decision
        self.held_frames += 1
        if not self._counted:  # one hold per stop of the policy, however many steps it holds
            self._counted = True
            self.holds += 1
        return Decision(ACTIONS[STOP], STOP, decision.probs, decision.latency_ms, True)

    def _released(self, decision: Decision, t: float) -> bool:
        """Whether the standoff release lets this stop go: on, stood long enough, and the policy unsure."""
        return (self.standoff_s is not None and t - self._slow_since >= self.standoff_s - 1e-9
                and float(decision.probs[STOP]) < self.sure_stop)

    def settings(self) -> dict:
        """The hold's settings, as results record them (the standoff's only when it is on)."""
        return StopHoldConfig(self.hold_s, self.creep_speed_mps, self.standoff_s, self.sure_stop,
                              self.lead_s).settings()

    def stats(self) -> dict:
        """This drive's counters, as results record them (the standoff's only when it is on)."""
        out = {"holds": self.holds, "held_frames": self.held_frames}
        return out if self.standoff_s is None else out | {"released_frames": self.released_frames}


def bundle_stop_hold(policy: "Policy") -> StopHold | None:
    """The hold ``policy``'s bundle manifest names (its ``stop_hold`` section) around ``policy``; None when the
    bundle has none (its stops are meant as the policy says them)."""
    sec = policy.bundle.manifest.stop_hold
    return None if sec is None else StopHold(policy, **sec.settings())
