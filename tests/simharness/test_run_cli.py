"""edge-run's user errors: a missing or corrupt bundle, contradictory options or a bad suite give one line and exit 2;
suites round-trip through their JSON file."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

from edgebc.simharness.judge.evaluate import main
from edgebc.simharness.judge.suite import RouteCase, Suite, SuiteError, default_suite


def one_line_error(capsys, argv) -> str:
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith("edge-run: error:") and "\n" not in err and "Traceback" not in err
    return err


def test_missing_bundle_is_one_line(capsys, tmp_path):
    err = one_line_error(capsys, [str(tmp_path / "nope"), "--out", str(tmp_path / "out")])
    assert "bundle not found" in err
    assert not (tmp_path / "out").exists()


def test_tampered_bundle_is_refused(capsys, tmp_path, toy_bundle):
    b = tmp_path / "bundle"
    shutil.copytree(toy_bundle, b)
    (b / "model.onnx").write_bytes((b / "model.onnx").read_bytes()[:100])
    assert "sha256" in one_line_error(capsys, [str(b), "--out", str(tmp_path / "out")])
    assert not (tmp_path / "out").exists()


def test_garbage_model_with_matching_hash_is_refused(capsys, tmp_path, toy_bundle):
    from edgebc.runtime.manifest import artifact_entry

    b = tmp_path / "bundle"
    shutil.copytree(toy_bundle, b)
    (b / "model.onnx").write_bytes(b"not an onnx model" * 10)
    m = json.loads((b / "manifest.json").read_text())
    m["artifacts"] = [artifact_entry(b, "model.onnx", "policy", "onnx")]
    (b / "manifest.json").write_text(json.dumps(m))
    assert "onnxruntime cannot load" in one_line_error(capsys, [str(b)])


def test_contradictory_options(capsys, toy_bundle):
    assert "not both" in one_line_error(capsys, [str(toy_bundle), "--expert"])
    assert "nothing to drive" in one_line_error(capsys, [])
    assert "choose one" in one_line_error(capsys, ["--expert", "--latency-ms", "5", "--profile", "cpu-2core"])
    assert "unknown device profile" in one_line_error(capsys, ["--expert", "--profile", "no-such-board"])


def test_bad_suite_files(capsys, tmp_path):
    assert "suite file not found" in one_line_error(capsys, ["--expert", "--suite", str(tmp_path / "none.json")])
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert "not valid JSON" in one_line_error(capsys, ["--expert", "--suite", str(bad)])
    bad.write_text(json.dumps({"format": "edgebc.suite", "format_version": 1, "episodes": [{"id": "a", "colour": 1}]}))
    assert "unknown key" in one_line_error(capsys, ["--expert", "--suite", str(bad)])


def test_suite_round_trips_and_pins_routes(tmp_path):
    s = Suite("mine", [RouteCase("a", town_seed=1001, route_index=3, seed=7, start=(1.0, 2.0), goal=(30.5, -4.0)),
                       RouteCase("b", town_seed=1002, route_index=0, seed=8)])
    back = Suite.load(s.save(tmp_path / "suite.json"))
    assert back == s
    assert back.cases[0].reset_options() == {"route": ((1.0, 2.0), (30.5, -4.0))}
    assert back.cases[1].reset_options() == {"route_index": 0}
    dup = s.to_dict()
    dup["episodes"].append(dup["episodes"][0])
    with pytest.raises(SuiteError, match="duplicate"):
        Suite.from_dict(dup)


def test_default_suite_is_held_out_and_seeded_by_route_not_order():
    s = default_suite(routes=25, routes_per_town=10)
    assert min(c.town_seed for c in s.cases) >= 1000  # edge-collect's default towns are 0..999
    assert [c.town_seed for c in s.cases].count(1000) == 10 and s.cases[-1].town_seed == 1002
    assert len({c.seed for c in s.cases}) == 25
    assert default_suite(routes=5).cases == s.cases[:5]


def test_console_script_prints_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "edgebc.simharness.judge.evaluate", str(tmp_path / "missing")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "bundle not found" in r.stderr


def test_a_failing_episode_in_a_worker_fails_the_run_cleanly(capsys, tmp_path):
    suite = Suite("broken", [RouteCase("a", town_file=str(tmp_path / "gone.json")),
                             RouteCase("b", town_file=str(tmp_path / "gone.json"), route_index=1)])
    s = suite.save(tmp_path / "suite.json")
    err = one_line_error(capsys, ["--expert", "--suite", str(s), "--workers", "2", "--out", str(tmp_path / "out")])
    assert "town layout not found" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv, want", [
    (["--control-hz", "0"], "argument --control-hz: expected a number in (0, "),
    (["--threads", "0"], "argument --threads: expected an integer in [1, 1024], got 0"),
    (["--workers", "0"], "argument --workers"),
    (["--latency-ms", "-1"], "argument --latency-ms"),
    (["--routes", "0"], "argument --routes"),
])
def test_out_of_range_arguments_are_one_line(capsys, tmp_path, argv, want):
    err = one_line_error(capsys, ["--expert", "--out", str(tmp_path / "out"), *argv])
    assert want in err
    assert not (tmp_path / "out").exists()
