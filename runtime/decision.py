"""``Decision``: what a policy decided for one frame, the type every driver of a policy reads.

Its own module, below the policy and what rewrites its decisions on the device (the safety filter, the stop hold),
so none of them imports another.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .actions import ACTIONS


@dataclass(frozen=True)
class Decision:
    """What a policy decided for one frame."""

    action: str
    action_id: int
    probs: np.ndarray  # shape (4,), float32, in ACTIONS order
    latency_ms: float
    #: True when something beside the policy changed its action, a SafetyFilter or a StopHold (``probs`` stay what
    #: the policy said).
    intervened: bool = False

    def to_dict(self) -> dict:
        return {"action": self.action, "action_id": self.action_id,
                "probs": dict(zip(ACTIONS, (float(p) for p in self.probs))), "latency_ms": self.latency_ms}
