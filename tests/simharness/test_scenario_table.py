"""The scenario table's split of at-fault collisions: those the sensors gave the driver under a second's warning of."""
from __future__ import annotations

from bench.scenario_table import LATE_S, late_tracked


def _hit(at_fault=True, **kw):
    return {"kind": "collision", "with": "vehicle", "at_fault": at_fault, **kw}


def test_late_tracked_counts_at_fault_actor_contacts_tracked_under_a_second_and_none_without_the_field():
    episodes = [
        {"collisions": [_hit(tracked_s=0.0), _hit(tracked_s=LATE_S - 0.1)]},  # never seen, seen too late
        {"collisions": [_hit(tracked_s=LATE_S), _hit(tracked_s=4.2)]},  # warned: the driver's to answer for
        {"collisions": [_hit(at_fault=False, tracked_s=0.0), {"kind": "collision", "with": "static",
                                                              "at_fault": True}]},
        {"collisions": []},
    ]
    assert late_tracked(episodes) == 2
    # Results written before the field, or driven without a perception model: nothing to say, not zero.
    assert late_tracked([{"collisions": [_hit()]}, {}]) is None
