"""The stop hold's settings: its defaults and bounds, their check, and the manifest section that ships them.

Its own module, so the manifest schema can hold the section without importing the hold, which wraps a ``Policy``
(``edgebc.runtime.stop_hold``).
"""
from __future__ import annotations

import math
from typing import Annotated

from msgspec import Meta, Struct

from .errors import EdgeBCError

#: How long a stop outlives the policy's last ``stop`` (s).
HOLD_S = 1.0
#: The speed (m/s) below which the hold lets go: from here the rider-limited stop takes about 1.5 m.
CREEP_SPEED_MPS = 1.5
#: The longest hold accepted (s): longer, a scooter would run on its memory, not on what it sees.
MAX_HOLD_S = 10.0
#: The highest creep speed accepted (m/s): above it the hold would never hold.
MAX_CREEP_SPEED_MPS = 20.0
#: How far ahead (s) the creep test looks at the speed the scooter is gaining (``StopHold``'s ``lead_s``): a stop
#: slows the scooter only once the loop's latency and the brake's ramp have passed. Pulling away at the rider
#: scooter's 2 m/s^2, it gains a * period + a^2 / (2 * brake jerk) = 0.2 + 0.67 m/s before its 3 m/s^3 brake
#: bites on a 0.1 s loop: the speed 0.43 s ahead at that acceleration, rounded up.
LEAD_S = 0.5
MAX_LEAD_S = 3.0
#: With a standoff release: how long (s) the scooter stands below the creep speed under the policy's stops before a
#: stop it is unsure of lets it edge on.
STANDOFF_S = 3.0
MAX_STANDOFF_S = 60.0
#: A stop this sure (the policy's probability of ``stop``) is never released: a red light's disc, a walker in front.
SURE_STOP = 0.99
STANDOFF_FIX = (f"give the standoff wait in seconds, 0 < S <= {MAX_STANDOFF_S:g}, and the sure-stop probability, "
                "0 < P <= 1")
#: edge-export's and edge-run's error for ``--stop-hold-speed`` given alone.
SPEED_NEEDS_HOLD = "--stop-hold-speed needs --stop-hold (it is the speed below which the hold lets go)"
STANDOFF_NEEDS_HOLD = "--stop-hold-standoff needs --stop-hold (the release is part of the hold)"
LEAD_FIX = f"give the hold's look-ahead in seconds, 0 <= S <= {MAX_LEAD_S:g}"
LEAD_NEEDS_HOLD = "--stop-hold-lead needs --stop-hold (it is how far ahead the hold reads the speed)"
FIX = (f"give the hold in seconds, 0 < H <= {MAX_HOLD_S:g}, and the creep speed in m/s, "
       f"0 <= V <= {MAX_CREEP_SPEED_MPS:g}")


class StopHoldConfig(Struct, forbid_unknown_fields=True, frozen=True):
    """The bundle manifest's ``stop_hold`` section: how a device holds this policy's stops
    (``edgebc.runtime.stop_hold.StopHold``), the hold it was judged with, written by ``edge-export --stop-hold``."""

    hold_s: Annotated[float, Meta(gt=0, le=MAX_HOLD_S)] = HOLD_S
    creep_speed_mps: Annotated[float, Meta(ge=0, le=MAX_CREEP_SPEED_MPS)] = CREEP_SPEED_MPS
    #: The standoff release's wait (``edge-export --stop-hold-standoff``); None (a manifest written before it): off.
    standoff_s: Annotated[float, Meta(gt=0, le=MAX_STANDOFF_S)] | None = None
    sure_stop: Annotated[float, Meta(gt=0, le=1)] = SURE_STOP
    #: The creep test's look-ahead (``LEAD_S``); None (a manifest written before it): 0, the speed as it is.
    lead_s: Annotated[float, Meta(ge=0, le=MAX_LEAD_S)] | None = None

    def settings(self) -> dict:
        """The ``StopHold`` keyword arguments, as results record them: the standoff's only when it is on; the
        look-ahead always (0 for a section written before it, the hold that bundle was judged with)."""
        out = {"hold_s": self.hold_s, "creep_speed_mps": self.creep_speed_mps, "lead_s": self.lead_s or 0.0}
        if self.standoff_s is not None:
            out |= {"standoff_s": self.standoff_s, "sure_stop": self.sure_stop}
        return out


class StopHoldError(EdgeBCError, ValueError):
    """A stop-hold setting is not a number or out of range."""


def _checked(name: str, v, hi: float, zero_ok: bool, fix: str) -> float:
    """``v`` as a float in (0, hi] (``[0, hi]`` with ``zero_ok``), or ``StopHoldError`` naming it and the fix."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise StopHoldError(f"stop-hold {name} {v!r} is not a number: {fix}") from None
    if not (math.isfinite(f) and (0.0 <= f if zero_ok else 0.0 < f) and f <= hi):
        raise StopHoldError(f"stop-hold {name} {v!r} is out of range: {fix}")
    return f


def check_settings(hold_s, creep_speed_mps) -> tuple[float, float]:
    """``(hold_s, creep_speed_mps)`` as floats, or ``StopHoldError`` naming the bad one and the fix."""
    return (_checked("hold", hold_s, MAX_HOLD_S, False, FIX),
            _checked("creep speed", creep_speed_mps, MAX_CREEP_SPEED_MPS, True, FIX))


def check_standoff(standoff_s, sure_stop=SURE_STOP) -> tuple[float, float]:
    """``(standoff_s, sure_stop)`` as floats, or ``StopHoldError`` naming the bad one and the fix."""
    return (_checked("standoff wait", standoff_s, MAX_STANDOFF_S, False, STANDOFF_FIX),
            _checked("sure stop", sure_stop, 1.0, False, STANDOFF_FIX))


def check_lead(lead_s) -> float:
    """``lead_s`` as a float in [0, MAX_LEAD_S], or ``StopHoldError`` and the fix."""
    return _checked("look-ahead", lead_s, MAX_LEAD_S, True, LEAD_FIX)
