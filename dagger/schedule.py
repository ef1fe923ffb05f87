"""The β schedule of DAgger: the probability, per round, that a step's executed action is the expert's.

Round 0 is the expert's own data (β = 1); the last round lets the policy drive alone (β = 0, ``linear``) or
nearly so (``exp``: β_k = decay^k, Ross et al.'s β_i = p^(i-1)).
"""
from __future__ import annotations

import math

SCHEDULES = ("linear", "exp")


def beta_for(round_k: int, rounds: int, schedule: str = "linear", decay: float = 0.5) -> float:
    """β of round ``round_k`` (0..rounds); round 0 is always 1."""
    if schedule not in SCHEDULES:
        raise ValueError(f"unknown beta schedule {schedule!r} (expected one of {', '.join(SCHEDULES)})")
    if not 0 <= round_k <= rounds:
        raise ValueError(f"round {round_k} is outside 0..{rounds}")
    if round_k == 0:
        return 1.0
    if schedule == "linear":
        return round(1.0 - round_k / rounds, 6)
    return round(math.pow(decay, round_k), 6)
