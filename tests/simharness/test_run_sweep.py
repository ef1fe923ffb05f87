"""edge-run --sweep: the command line becomes an edge-sweep with one row per swept value (table, JSON, PNG);
latency reaches the episodes (and the stops, planned with it, still serve a stop-sign street's signs);
``--profile all`` is every packaged profile; bad axes are one line; a resume runs nothing new; edge-sweep takes
--controls and the trust flags."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("edgebc.simharness.env")

from edgebc.runtime.device import load_profile, profile_names  # noqa: E402
from edgebc.simharness.judge.evaluate import main  # noqa: E402
from edgebc.simharness.judge.suite import RouteCase, Suite  # noqa: E402
from edgebc.simharness.judge.sweep import main as sweep_main  # noqa: E402
from edgebc.simharness.world.layout import Node, Road, StopSign, TownLayout  # noqa: E402


def stop_sign_street() -> TownLayout:
    """A 90 m street east with side roads north at x=0 and x=40, a stop sign on each approach along it."""
    xs = (-20.0, 0.0, 40.0, 70.0)
    nodes = [Node(i, x, 0.0) for i, x in enumerate(xs)] + [Node(4 + k, x, 40.0) for k, x in enumerate(xs[1:3])]
    pairs = [(0, 1), (1, 2), (2, 3), (1, 4), (2, 5)]
    by_id = {n.id: n for n in nodes}
    roads = tuple(Road(i, a, b, ((by_id[a].x, by_id[a].y), (by_id[b].x, by_id[b].y))) for i, (a, b) in enumerate(pairs))
    return TownLayout(tuple(nodes), roads, stop_signs=(StopSign(0, 1, 0), StopSign(1, 2, 1)))


@pytest.fixture(scope="module")
def street_suite(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("street")
    stop_sign_street().save(tmp / "street.json")
    case = RouteCase("street", start=(-15.0, -1.75), goal=(65.0, -1.75), town_file=str(tmp / "street.json"))
    return Suite("street", [case]).save(tmp / "suite.json")


@pytest.fixture(scope="module")
def latency_sweep(street_suite, tmp_path_factory):
    """The expert on the stop-sign street at 0 and 300 ms of action latency."""
    out = tmp_path_factory.mktemp("sweep") / "out"
    rc = main(["--expert", "--suite", str(street_suite), "--sweep", "latency=0,300", "--out", str(out),
               "--workers", "2"])
    assert rc == 0
    return out


def test_a_latency_sweep_writes_one_row_per_value_a_table_and_a_plot(latency_sweep, capsys):
    out = latency_sweep
    res = json.loads((out / "results.json").read_text())
    assert res["format"] == "edgebc.sweep_results" and res["axes"] == ["latency"]
    assert [r["latency"] for r in res["rows"]] == [0.0, 300.0]
    assert [r["latency_ms_used"] for r in res["rows"]] == [0.0, 300.0]
    assert all(r["episodes"] == 1 and r["errors"] == 0 for r in res["rows"])
    md = (out / "results.md").read_text()
    assert "| expert | 0 |" in md and "| expert | 300 |" in md and "stop signs run %" in md
    assert (out / "plots" / "latency.png").read_bytes()[:4] == b"\x89PNG"
    # the folder is an edge-sweep output: edge-sweep's marker, records keyed for a resume
    assert json.loads((out / "sweep.json").read_text())["format"] == "edgebc.sweep_output"
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 2


def test_latency_reaches_the_episodes_and_the_stops_are_planned_with_it(latency_sweep):
    rows = json.loads((latency_sweep / "results.json").read_text())["rows"]
    by = {r["latency"]: r for r in rows}
    assert by[300.0]["latency_ms_used"] == 300.0
    episodes = [json.loads(line) for line in (latency_sweep / "episodes.jsonl").read_text().splitlines()]
    steps = {e["axes"]["latency"]: e["episode"]["steps"] for e in episodes}
    assert steps[300.0] != steps[0.0]  # the late commands drove a different episode
    # a stop becomes active earlier by what the scooter covers before the command lands, so the expert serves
    # every sign 300 ms late as it does at once (it ran them before the reach counted the latency)
    assert by[0.0]["stop_sign_violation_pct"] == 0.0
    assert by[300.0]["stop_sign_violation_pct"] == 0.0


def test_resume_runs_nothing_new(latency_sweep, street_suite, capsys):
    before = (latency_sweep / "episodes.jsonl").read_bytes()
    rc = main(["--expert", "--suite", str(street_suite), "--sweep", "latency=0,300", "--out", str(latency_sweep),
               "--resume"])
    assert rc == 0
    assert "(2 kept from before, 0 run, 0 errors)" in capsys.readouterr().out
    assert (latency_sweep / "episodes.jsonl").read_bytes() == before
    # without --resume an earlier sweep is never overwritten silently
    rc = main(["--expert", "--suite", str(street_suite), "--sweep", "latency=0,300", "--out", str(latency_sweep)])
    assert rc == 2 and "--resume continues it" in capsys.readouterr().err


def test_profile_all_is_every_packaged_profile(street_suite, tmp_path):
    out = tmp_path / "out"
    rc = main(["--expert", "--suite", str(street_suite), "--profile", "all", "--max-time-s", "1", "--out", str(out),
               "--workers", "1"])
    assert rc == 0
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert [r["profile"] for r in rows] == profile_names() and len(rows) >= 4
    for r in rows:
        budget = load_profile(r["profile"]).budget
        assert (r["latency_ms_used"], r["control_hz_used"]) == (budget.latency_p99_ms, budget.control_rate_hz)


def test_a_noise_and_dynamics_grid_reaches_the_episodes(street_suite, tmp_path):
    out = tmp_path / "out"
    rc = main(["--expert", "--suite", str(street_suite), "--sweep", "noise=none,consumer", "--sweep",
               "dynamics=nominal,heavy-rider", "--localizer", "fused", "--max-time-s", "2", "--out", str(out),
               "--workers", "2"])
    assert rc == 0
    recs = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(recs) == 4 and len(json.loads((out / "results.json").read_text())["rows"]) == 4
    for r in recs:
        run, pert = r["config"]["run"], r["episode"].get("perturbation", {})
        assert run["noise"] == r["axes"]["noise"] and run["dynamics"] == r["axes"]["dynamics"]
        assert run["noise_model"]["localizer"] == "fused"  # the fixed --localizer holds for every noise value
        err = pert["pose_error_m"]["mean"]  # the fused estimate of an exact fix is near exact, of a noisy one not
        assert err > 0.1 if r["axes"]["noise"] == "consumer" else err < 0.01
        if r["axes"]["dynamics"] == "heavy-rider":
            assert pert["dynamics"]["mass_kg"] == 140.0


@pytest.mark.parametrize("argv, want", [
    (["--sweep", "latncy=0,100"], "--sweep latncy: unknown axis (the axes are latency_ms, control_hz, latency"),
    (["--sweep", "latency=0,-5"], "--sweep latency=-5: a latency is a number of ms >= 0"),
    (["--sweep", "latency"], "--sweep 'latency': give AXIS=V1,V2"),
    (["--sweep", "noise=gps"], "--sweep noise=gps: --noise 'gps' is neither a preset"),
    (["--sweep", "profile=nano"], "--sweep profile=nano: unknown device profile 'nano'"),
    (["--sweep", "latency=0", "--latency-ms", "5"], "--sweep latency sets the latency of every episode: drop"),
    (["--sweep", "town_seed=1000,1001"], "--sweep town_seed: edge-run drives one suite"),
    (["--resume"], "--resume and --fresh continue or restart a sweep"),
])
def test_a_bad_sweep_is_one_line(capsys, tmp_path, argv, want):
    rc = main(["--expert", "--out", str(tmp_path / "out"), *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "Traceback" not in err
    assert err.startswith("edge-run: error:") and want in err
    assert not (tmp_path / "out").exists()


def test_edge_sweep_honours_controls_and_checks_trusted_keys(tmp_path, capsys):
    spec = tmp_path / "sweep.toml"
    spec.write_text('policies = ["expert"]\n[suite]\ntown_seeds = [1000]\nroutes_per_town = 1\n'
                    "[axes]\nlatency_ms = [0]\n[run]\nmax_time_s = 1\n")
    rc = sweep_main([str(spec), "--out", str(tmp_path / "a"), "--controls", "all", "--workers", "1"])
    assert rc == 0
    rec = json.loads((tmp_path / "a" / "episodes.jsonl").read_text().splitlines()[0])
    assert rec["config"]["case"]["controls"] == {"lights": 0.2, "stop": 0.2, "all_way": 0.6}
    rc = sweep_main([str(spec), "--out", str(tmp_path / "b"), "--controls", "lights=2"])
    assert rc == 2 and "--controls" in capsys.readouterr().err
    rc = sweep_main([str(spec), "--out", str(tmp_path / "c"), "--trusted-keys", str(tmp_path / "none.pub")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--trusted-keys: no such file" in err and "\n" not in err


def test_measured_latency_is_measured_once_and_kept_for_a_resume(street_suite, toy_bundle, tmp_path, capsys):
    out = tmp_path / "out"
    argv = [str(toy_bundle), "--suite", str(street_suite), "--sweep", "latency=measured,jetson-nano",
            "--max-time-s", "1", "--out", str(out), "--workers", "1"]
    assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    (measured,) = res["measured_latency_ms"].values()
    used = {r["latency"]: r["latency_ms_used"] for r in res["rows"]}
    assert used == {"measured": measured, "jetson-nano": load_profile("jetson-nano").budget.latency_p99_ms}
    assert "| latency ms |" in (out / "results.md").read_text()  # named values show the ms they stood for
    assert main([*argv, "--resume"]) == 0  # the kept measurement keys the episodes alike: nothing runs again
    assert "(2 kept from before, 0 run, 0 errors)" in capsys.readouterr().out


def test_a_safety_filter_axis_runs_the_filter_edge_run_would_for_each_loop(street_suite, tmp_path):
    out = tmp_path / "out"
    rc = main(["--expert", "--suite", str(street_suite), "--sweep", "safety_filter=off,on", "--sweep",
               "latency=0,100", "--max-time-s", "1", "--out", str(out), "--workers", "1"])
    assert rc == 0
    runs = {(r["axes"]["safety_filter"], r["axes"]["latency"]): r["config"]["run"]
            for r in map(json.loads, (out / "episodes.jsonl").read_text().splitlines())}
    assert runs[("off", 0.0)]["safety_filter"] == {} and runs[("off", 0.0)]["range_sensors"] == {}
    # on: range sensors on the scooter, and the default filter brakes one period plus the latency after a reading
    assert runs[("on", 0.0)]["range_sensors"] and runs[("on", 0.0)]["safety_filter"]["latency_s"] == 0.1
    assert runs[("on", 100.0)]["safety_filter"]["latency_s"] == 0.2
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert [("safety_interventions_per_km" in r) for r in rows] == [False, True, False, True]
