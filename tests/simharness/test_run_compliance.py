"""Per-approach compliance on a scripted drive: the counts edge-run reports equal a hand count."""
from __future__ import annotations

import pytest

from edgebc.runtime.actions import Action

pytest.importorskip("edgebc.simharness.env")

from edgebc.simharness.env import DrivingEnv  # noqa: E402
from edgebc.simharness.judge import report  # noqa: E402
from edgebc.simharness.judge.evaluate import RunConfig, run_episode  # noqa: E402
from edgebc.simharness.judge.scoring import EpisodeResult, aggregate  # noqa: E402
from edgebc.simharness.judge.suite import RouteCase  # noqa: E402
from edgebc.simharness.world.layout import Node, Road, StopSign, TownLayout, TrafficLight  # noqa: E402

ALWAYS_RED = {"green_s": 1.0, "yellow_s": 0.0, "red_s": 1000.0, "offset_s": 1.0}


def three_junction_street() -> TownLayout:
    """A street east from x=-60 to x=200 with side roads north at x=0, 60, 120: a stop sign on the
    approach to the first two junctions, an always-red light on the approach to the third."""
    xs = (-60.0, 0.0, 60.0, 120.0, 200.0)
    nodes = [Node(i, x, 0.0) for i, x in enumerate(xs)] + [Node(5 + k, x, 40.0) for k, x in enumerate(xs[1:4])]
    pairs = [(0, 1), (1, 2), (2, 3), (3, 4), (1, 5), (2, 6), (3, 7)]
    by_id = {n.id: n for n in nodes}
    roads = tuple(
        Road(i, a, b, ((by_id[a].x, by_id[a].y), (by_id[b].x, by_id[b].y))) for i, (a, b) in enumerate(pairs)
    )
    return TownLayout(
        tuple(nodes),
        roads,
        traffic_lights=(TrafficLight(0, 3, 2, **ALWAYS_RED),),
        stop_signs=(StopSign(0, 1, 0), StopSign(1, 2, 1)),
    )


class ServesTheFirstSignOnly:
    """Forward all the way, except that it stops for stop sign 0 (as the expert would) until it is served."""

    name = "scripted"

    def decide(self, obs, env):
        st = env.state.active_stop
        if st is not None and st.kind == "stop_sign" and st.ref == 0:
            return int(Action.STOP), 0.0
        return int(Action.FORWARD), 0.0


def test_per_approach_counts_equal_a_hand_count():
    case = RouteCase("street", start=(-50.0, -1.75), goal=(190.0, -1.75))
    with DrivingEnv(three_junction_street()) as env:
        ep = run_episode(case, RunConfig(plots=False), ServesTheFirstSignOnly(), env=env)["episode"]
    # by hand: sign 0 served, sign 1 rolled through, the red light run
    assert ep["termination"] == "goal"
    assert (ep["stop_sign_approaches"], ep["stop_signs"]) == (2, 1)
    assert (ep["light_approaches"], ep["red_lights"]) == (1, 1)

    agg = aggregate([EpisodeResult(**{k: ep[k] for k in EpisodeResult.__dataclass_fields__})])
    assert agg["stop_sign_violation_pct"] == pytest.approx(50.0)
    assert agg["red_light_violation_pct"] == pytest.approx(100.0)
    assert agg["controlled_approaches_per_km"] == pytest.approx(3 / (ep["distance_m"] / 1000), rel=1e-3)
    md = report.summary_markdown({"config": {}, "aggregate": agg, "episodes": [ep]})
    assert "| stop signs run / approaches | 1 / 2 (50.0 %) |" in md
    assert "1 / 1 (100.0 %)" in report.summary_terminal({"aggregate": agg})
