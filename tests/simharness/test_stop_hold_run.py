"""edge-run --stop-hold: the hold sits between the policy and the safety filter (the filter sees the held command,
and its own stops are never held), results record its settings and counts, and a bad value is one line."""
from __future__ import annotations

import json
import math
from types import SimpleNamespace

import pytest

from edgebc.runtime.actions import Action
from edgebc.runtime.safety import SafetyFilterConfig
from edgebc.runtime.stop_hold import LEAD_S
from edgebc.simharness.judge.drivers import SafetyFilteredDriver, StopHeldDriver, make_driver
from edgebc.simharness.judge.evaluate import main as edge_run
from edgebc.simharness.judge.runconfig import RunConfig
from edgebc.simharness.judge.suite import RouteCase, Suite
from edgebc.simharness.world.town import t_junction
from edgebc.testing.toybundle import with_manifest_section

F, S = int(Action.FORWARD), int(Action.STOP)
CLEAR = [math.inf] * 5


class Scripted:
    """A driver that says the given actions, one per step."""

    name = "scripted"

    def __init__(self, actions):
        self.actions, self.last_probs = iter(actions), None

    def decide(self, obs, env):
        return next(self.actions), 0.1


def drive(driver, steps, speed=5.0, ranges=lambda k: CLEAR):
    env = SimpleNamespace(t=0.0, state=SimpleNamespace(speed=speed), ranges=CLEAR)
    out = []
    for k in range(steps):
        env.t, env.ranges = k * 0.1, ranges(k)
        out.append(driver.decide(None, env)[0])
    return out


def test_hold_inside_the_filter_holds_the_policys_stop_and_never_the_filters():
    cfg = SafetyFilterConfig(sensor_range_m=None).to_dict()
    cfg["beam_angles_deg"] = list(cfg["beam_angles_deg"])
    # The policy says stop once, then forward; the filter sees an obstacle 2 m ahead on steps 20-24 only.
    wall = lambda k: [math.inf, math.inf, 2.0, math.inf, math.inf] if 20 <= k < 25 else CLEAR  # noqa: E731
    driver = SafetyFilteredDriver(StopHeldDriver(Scripted([S] + [F] * 49), {"hold_s": 1.0, "creep_speed_mps": 1.5}),
                                  cfg)
    driver.reset()
    ids = drive(driver, 50, ranges=wall)
    assert ids[:11] == [S] * 11 and ids[11:20] == [F] * 9  # the policy's stop, held 1 s
    first_go = 20 + ids[20:].index(F)
    assert all(a == S for a in ids[20:first_go]) and first_go >= 25  # the filter's stop, released by the filter
    assert all(a == F for a in ids[first_go:])  # ... and not held on past it
    extra = driver.extra()
    assert extra["stop_hold_steps_n"] == 10 and extra["stop_hold_holds_n"] == 1
    assert extra["safety_override_steps_n"] == first_go - 20
    driver.reset()  # the filter's reset resets the hold inside it too
    assert driver.extra()["stop_hold_steps_n"] == 0


def test_make_driver_stacks_policy_hold_filter():
    cfg = SafetyFilterConfig().to_dict() | {"beam_angles_deg": [0.0]}
    d = make_driver(RunConfig(expert=True, stop_hold={"hold_s": 2.0, "creep_speed_mps": 1.0}, safety_filter=cfg))
    assert isinstance(d, SafetyFilteredDriver) and isinstance(d.inner, StopHeldDriver)
    assert d.inner.hold.settings() == {"hold_s": 2.0, "creep_speed_mps": 1.0, "lead_s": LEAD_S}
    assert not isinstance(make_driver(RunConfig(expert=True)), (SafetyFilteredDriver, StopHeldDriver))


@pytest.fixture(scope="module")
def forward_bundle(tmp_path_factory):
    from edgebc.testing.toybundle import write_toy_bundle

    return write_toy_bundle(tmp_path_factory.mktemp("fwd") / "bundle", constant="forward")


def test_edge_run_records_the_hold_and_leaves_the_filters_stop_at_a_wall_alone(tmp_path, capsys, forward_bundle):
    walls = ((-20.0, -1.75, 2.0, 6.0),)
    t_junction(walls=walls).save(tmp_path / "wall.json")
    Suite("wall", [RouteCase("wall", town_file=str(tmp_path / "wall.json"), start=(-50.0, -1.75),
                             goal=(40.0, -1.75), seed=1)]).save(tmp_path / "suite.json")
    common = [str(forward_bundle), "--suite", str(tmp_path / "suite.json"), "--workers", "1", "--no-plots",
              "--latency-ms", "0", "--max-time-s", "12", "--safety-filter"]
    assert edge_run(common + ["--out", str(tmp_path / "filter")]) == 0
    assert edge_run(common + ["--stop-hold", "1.5", "--stop-hold-speed", "1", "--out", str(tmp_path / "both")]) == 0
    assert "stop held 1.5 s above 1 m/s" in capsys.readouterr().out
    alone = json.loads((tmp_path / "filter" / "results.json").read_text())
    both = json.loads((tmp_path / "both" / "results.json").read_text())
    assert alone["config"]["stop_hold"] == {} and "stop_hold_steps_n" not in alone["aggregate"]
    assert both["config"]["stop_hold"] == {"hold_s": 1.5, "creep_speed_mps": 1.0, "lead_s": LEAD_S}
    # The policy never says stop, so nothing is held: the filter's stop at the wall is not the policy's.
    assert both["aggregate"]["stop_hold_steps_n"] == 0 and both["aggregate"]["stop_hold_steps_per_km"] == 0
    ep_a, ep_b = alone["episodes"][0], both["episodes"][0]
    assert ep_b["safety_override_steps_n"] == ep_a["safety_override_steps_n"] > 10
    assert ep_b["completion_pct"] == ep_a["completion_pct"] and ep_b["collisions_n"] == 0


def test_the_driver_releases_an_unsure_stop_on_what_the_policy_says_of_the_frame_without_tracks():
    import numpy as np

    from edgebc.runtime.decision import Decision
    from edgebc.runtime.imagespec import TRACK_VALUE

    class Policy:  # unsure of its stop while a track is drawn; forward on the clear frame
        spec = SimpleNamespace(tracks=True)

        def act(self, image):
            p = np.array([0.1, 0.05, 0.05, 0.8] if (image == TRACK_VALUE).any() else [0.9, 0, 0, 0.1], np.float32)
            return Decision("x", int(p.argmax()), p, 0.1)

    class Inner:
        name, policy = "policy", Policy()

        def decide(self, obs, env):
            d = self.policy.act(obs)
            self.last_probs = d.probs
            return d.action_id, 0.1

    frame = np.zeros((8, 8), np.uint8)
    frame[3, 3] = TRACK_VALUE
    env = SimpleNamespace(t=0.0, state=SimpleNamespace(speed=0.0))
    driver = StopHeldDriver(Inner(), {"hold_s": 1.0, "creep_speed_mps": 1.5, "standoff_s": 1.0})
    ids = []
    for k in range(15):
        env.t = 0.1 * k
        ids.append(driver.decide(frame, env)[0])
    assert ids[:10] == [S] * 10 and ids[10:] == [F] * 5
    assert driver.extra()["stop_hold_released_steps_n"] == 5


def test_edge_run_records_the_standoff_release_and_a_bundle_without_tracks_is_never_released(tmp_path):
    from edgebc.testing.toybundle import write_toy_bundle

    suite = _one_route_suite(tmp_path)
    bundle = write_toy_bundle(tmp_path / "b", constant="stop", margin=2.0)  # p(stop) 0.71, no tracks layer
    out = tmp_path / "run"
    assert edge_run([str(bundle), "--suite", str(suite), "--workers", "1", "--no-plots", "--latency-ms", "0",
                     "--max-time-s", "6", "--stop-hold", "--stop-hold-standoff", "1", "--out", str(out)]) == 0
    res = json.loads(out.joinpath("results.json").read_text())
    assert res["config"]["stop_hold"] == {"hold_s": 1.0, "creep_speed_mps": 1.5, "lead_s": LEAD_S, "standoff_s": 1.0,
                                          "sure_stop": 0.99}
    # nothing to erase, so nothing to ask: the unsure stop stands (the release is for perceived actors)
    assert res["episodes"][0]["distance_m"] < 0.5 and res["aggregate"]["stop_hold_released_steps_n"] == 0


@pytest.mark.parametrize("argv, want", [
    (["--stop-hold-standoff"], "--stop-hold-standoff needs --stop-hold"),
    (["--stop-hold", "--stop-hold-standoff", "-1"], "stop-hold standoff wait '-1' is out of range"),
    (["--stop-hold", "abc"], "stop-hold hold 'abc' is not a number"),
    (["--stop-hold", "0"], "stop-hold hold '0' is out of range"),
    (["--stop-hold", "1", "--stop-hold-speed", "-2"], "stop-hold creep speed '-2' is out of range"),
    (["--stop-hold-speed", "1"], "--stop-hold-speed needs --stop-hold"),
    (["--stop-hold-lead", "0.5"], "--stop-hold-lead needs --stop-hold"),
    (["--stop-hold", "--stop-hold-lead", "-1"], "stop-hold look-ahead '-1' is out of range"),
])
def test_bad_stop_hold_is_one_line(capsys, tmp_path, forward_bundle, argv, want):
    rc = edge_run([str(forward_bundle), "--routes", "1", *argv, "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and want in err
    assert not (tmp_path / "out").exists()


def test_stop_hold_may_take_the_bundle_like_the_safety_filter(tmp_path, capsys, forward_bundle):
    # `edge-run --stop-hold BUNDLE`: the optional value took the bundle folder; the default hold applies.
    rc = edge_run(["--stop-hold", str(forward_bundle), "--stop-hold-speed", "x", "--routes", "1",
                   "--out", str(tmp_path / "out")])
    assert rc == 2 and "stop-hold creep speed 'x' is not a number" in capsys.readouterr().err


def test_a_sweep_carries_the_hold_into_every_combination(tmp_path, forward_bundle):
    _one_route_suite(tmp_path)
    out = tmp_path / "sweep"
    assert edge_run([str(forward_bundle), "--suite", str(tmp_path / "suite.json"), "--stop-hold", "2",
                     "--sweep", "latency=0,100", "--max-time-s", "2", "--workers", "1", "--out", str(out)]) == 0
    runs = [json.loads(r)["config"]["run"] for r in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(runs) == 2 and all(r["stop_hold"] == {"hold_s": 2.0, "creep_speed_mps": 1.5, "lead_s": LEAD_S}
                                  for r in runs)


def _with_manifest_hold(bundle, dst, section):
    return with_manifest_section(bundle, dst, "stop_hold", section)


def _one_route_suite(tmp_path):
    """A one-route suite on the T-junction town: the suite file's path."""
    t_junction().save(tmp_path / "town.json")
    Suite("t", [RouteCase("t", town_file=str(tmp_path / "town.json"), start=(-50.0, -1.75), goal=(40.0, -1.75),
                          seed=1)]).save(tmp_path / "suite.json")
    return tmp_path / "suite.json"


def test_stop_hold_without_a_value_is_the_bundles_then_the_defaults(tmp_path, capsys, forward_bundle):
    _one_route_suite(tmp_path)
    held = _with_manifest_hold(forward_bundle, tmp_path / "held", {"hold_s": 2.5, "creep_speed_mps": 0.5})
    common = ["--suite", str(tmp_path / "suite.json"), "--max-time-s", "1", "--workers", "1", "--no-plots"]
    # A manifest written before the look-ahead holds as it was judged (lead 0); a hold given or by default looks ahead.
    cases = {  # out: (argv, the hold driven, where it came from)
        "manifest": ([str(held), "--stop-hold"], {"hold_s": 2.5, "creep_speed_mps": 0.5, "lead_s": 0.0},
                     "bundle manifest"),
        "speed": ([str(held), "--stop-hold", "--stop-hold-speed", "1"],
                  {"hold_s": 2.5, "creep_speed_mps": 1.0, "lead_s": 0.0}, "bundle manifest"),
        "lead": ([str(held), "--stop-hold", "--stop-hold-lead", "0.25"],
                 {"hold_s": 2.5, "creep_speed_mps": 0.5, "lead_s": 0.25}, "bundle manifest"),
        "given": ([str(held), "--stop-hold", "3"], {"hold_s": 3.0, "creep_speed_mps": 1.5, "lead_s": LEAD_S},
                  "--stop-hold"),
        "defaults": ([str(forward_bundle), "--stop-hold"], {"hold_s": 1.0, "creep_speed_mps": 1.5, "lead_s": LEAD_S},
                     "defaults"),
        "off": ([str(held)], {}, ""),
    }
    for out, (argv, want, source) in cases.items():
        assert edge_run(argv + common + ["--out", str(tmp_path / out)]) == 0, out
        cfg = json.loads((tmp_path / out / "results.json").read_text())["config"]
        assert (cfg["stop_hold"], cfg["stop_hold_source"]) == (want, source), out
    assert "stop held 2.5 s above 0.5 m/s (bundle manifest)" in capsys.readouterr().out


def test_a_manifest_with_a_bad_stop_hold_is_refused_in_one_line(tmp_path, forward_bundle):
    from edgebc.runtime import BundleError, load

    for bad, field in (({"hold_s": 0}, "hold_s"), ({"creep_speed_mps": -1}, "creep_speed_mps"),
                       ({"hold": 1}, "hold")):
        b = _with_manifest_hold(forward_bundle, tmp_path / f"b_{field}", bad)
        with pytest.raises(BundleError) as e:
            load(b)
        assert "stop_hold" in str(e.value) and field in str(e.value) and "\n" not in str(e.value)


def test_a_stop_hold_axis_sweeps_the_bundles_hold_against_none(tmp_path, forward_bundle, capsys):
    _one_route_suite(tmp_path)
    held = _with_manifest_hold(forward_bundle, tmp_path / "held", {"hold_s": 2.5, "creep_speed_mps": 0.5})
    common = ["--suite", str(tmp_path / "suite.json"), "--max-time-s", "1", "--workers", "1"]
    want = {"off": ({}, ""), "on": ({"hold_s": 2.5, "creep_speed_mps": 0.5, "lead_s": 0.0}, "bundle manifest")}
    assert edge_run([str(held), *common, "--sweep", "stop_hold=off,on", "--out", str(tmp_path / "s")]) == 0
    rows = [json.loads(r) for r in (tmp_path / "s" / "episodes.jsonl").read_text().splitlines()]
    got = {r["axes"]["stop_hold"]: (r["config"]["run"]["stop_hold"], r["config"]["run"]["stop_hold_source"])
           for r in rows}
    assert got == want
    # The axis says which hold: a fixed one beside it is a contradiction, refused in one line.
    assert edge_run([str(held), *common, "--sweep", "stop_hold=off,on", "--stop-hold", "2",
                     "--out", str(tmp_path / "s2")]) == 2
    assert "--sweep stop_hold runs the hold edge-run --stop-hold would" in capsys.readouterr().err


def test_the_expert_has_no_confidence_for_a_standoff_release(tmp_path, capsys):
    rc = edge_run(["--expert", "--routes", "1", "--stop-hold", "--stop-hold-standoff", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "the expert has none" in err
