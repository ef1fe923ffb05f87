"""edge-export --stop-hold writes the manifest's stop_hold section, checked before any work, and on the device
runtime.stop_hold.bundle_stop_hold builds that hold around the loaded policy; a bundle without it has none."""
from __future__ import annotations

import json

import numpy as np
import pytest

from edgebc.export.cli import main as export_main
from edgebc.runtime import load
from edgebc.runtime.actions import Action
from edgebc.runtime.decision import Decision
from edgebc.runtime.stop_hold import LEAD_S, bundle_stop_hold


def test_the_exported_hold_ships_and_holds_on_the_device(tiny_runs, tiny_data, tmp_path):
    out = tmp_path / "b"
    assert export_main([str(tiny_runs["mlp"]), "--out", str(out), "--parity", str(tiny_data["held"]),
                        "--stop-hold", "2", "--stop-hold-speed", "0.5"]) == 0
    assert json.loads((out / "manifest.json").read_text())["stop_hold"] == {"hold_s": 2.0, "creep_speed_mps": 0.5,
                                                                           "lead_s": LEAD_S}
    policy = load(out)
    hold = bundle_stop_hold(policy)
    assert hold is not None and hold.policy is policy and hold.settings() == {"hold_s": 2.0, "creep_speed_mps": 0.5,
                                                                        "lead_s": LEAD_S}
    image = np.zeros(policy.spec.shape, np.uint8)
    said = policy.act(image)
    # Whatever the policy says of this frame, a stop said at t=0 still holds at 1.9 s at 1 m/s, not at 2.1 s.
    hold.filter(Decision("stop", int(Action.STOP), said.probs, 0.0), 1.0, 0.0)
    assert hold.act(image, speed=1.0, t=1.9).action_id == int(Action.STOP)
    assert hold.act(image, speed=1.0, t=2.1).action_id == said.action_id


def test_the_standoff_release_ships_in_the_manifest_and_reads_the_policy_s_confidence(tiny_runs, tiny_data, tmp_path):
    out = tmp_path / "b"
    assert export_main([str(tiny_runs["mlp"]), "--out", str(out), "--parity", str(tiny_data["held"]),
                        "--stop-hold", "--stop-hold-standoff", "2.5"]) == 0
    section = json.loads((out / "manifest.json").read_text())["stop_hold"]
    assert section == {"hold_s": 1.0, "creep_speed_mps": 1.5, "lead_s": LEAD_S, "standoff_s": 2.5, "sure_stop": 0.99}
    hold = bundle_stop_hold(load(out))
    assert hold.settings() == section
    probs = np.array([0.1, 0.05, 0.05, 0.8], np.float32)  # an unsure stop
    clear = lambda: Decision("left", int(Action.LEFT), probs, 0.0)  # noqa: E731 (the frame without its tracks)
    said = [hold.filter(Decision("stop", int(Action.STOP), probs, 0.0), 0.0, 0.1 * k, clear=clear).action_id
            for k in range(30)]
    assert said[:25] == [int(Action.STOP)] * 25 and said[25:] == [int(Action.LEFT)] * 5


def test_a_bundle_exported_without_it_has_no_hold(tiny_runs, tiny_data, tmp_path):
    out = tmp_path / "b"
    assert export_main([str(tiny_runs["mlp"]), "--out", str(out), "--parity", str(tiny_data["held"])]) == 0
    assert "stop_hold" not in json.loads((out / "manifest.json").read_text())
    assert bundle_stop_hold(load(out)) is None


@pytest.mark.parametrize("argv, want", [
    (["--stop-hold", "0"], "stop-hold hold '0' is out of range"),
    (["--stop-hold", "1", "--stop-hold-speed", "fast"], "stop-hold creep speed 'fast' is not a number"),
    (["--stop-hold-speed", "1"], "--stop-hold-speed needs --stop-hold"),
    (["--stop-hold-standoff"], "--stop-hold-standoff needs --stop-hold"),
    (["--stop-hold", "--stop-hold-standoff", "0"], "stop-hold standoff wait '0' is out of range"),
    (["--stop-hold-lead", "1"], "--stop-hold-lead needs --stop-hold"),
    (["--stop-hold", "--stop-hold-lead", "4"], "stop-hold look-ahead '4' is out of range"),
])
def test_a_bad_hold_is_one_line_and_writes_nothing(tiny_runs, tmp_path, capsys, argv, want):
    assert export_main([str(tiny_runs["mlp"]), "--out", str(tmp_path / "b"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("edge-export") and "\n" not in err and want in err
    assert not (tmp_path / "b").exists()
