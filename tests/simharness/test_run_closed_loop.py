"""edge-run in closed loop on a tiny suite, through the real runtime and the real DrivingEnv: the expert
succeeds, a policy that always stops is blocked, one that always goes forward leaves the road or crashes,
and results do not depend on the worker count."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from edgebc.runtime.actions import ACTIONS, action_id
from edgebc.runtime.atomic import atomic_write_json
from edgebc.runtime.imagespec import ImageSpec
from edgebc.runtime.manifest import FORMAT, FORMAT_VERSION, artifact_entry

pytest.importorskip("edgebc.simharness.env")

from edgebc.simharness.judge.evaluate import RunConfig, evaluate, main  # noqa: E402
from edgebc.simharness.judge.suite import RouteCase, Suite  # noqa: E402

TOWN_SEED = 1000  # a held-out evaluation town, "small" scale (about 200 m x 200 m)


def turning_routes(n: int = 2) -> Suite:
    """``n`` short routes (about 40 m) in the test town, each through one junction turn with no light or sign:
    the expert must turn, a policy that only goes forward cannot."""
    import math

    from edgebc.simharness.env import DrivingEnv

    env = DrivingEnv(None, town_seed=TOWN_SEED)
    net, cases = env.net, []
    try:
        for lane in net.lanes:
            if lane.blocked or lane.stop_control is not None or lane.length < 30:
                continue
            for con in net.graph.successors(lane.id):
                (nxt,) = list(net.graph.successors(con))
                out = net.segments[nxt]
                h_in = lane.points[-1] - lane.points[-2]
                h_out = out.points[1] - out.points[0]
                turn = math.degrees(abs(math.atan2(h_in[0] * h_out[1] - h_in[1] * h_out[0], h_in @ h_out)))
                if out.blocked or out.length < 25 or not 60 < turn < 120:
                    continue
                start = lane.points[-1] - 20 * h_in / (h_in @ h_in) ** 0.5
                goal = out.points[0] + 15 * h_out / (h_out @ h_out) ** 0.5
                k = len(cases)
                cases.append(RouteCase(f"turn{k}", town_seed=TOWN_SEED, route_index=k, seed=k,
                                       start=(float(start[0]), float(start[1])), goal=(float(goal[0]), float(goal[1]))))
                break
            if len(cases) == n:
                break
    finally:
        env.close()
    assert len(cases) == n
    return Suite("test-turns", cases)


def constant_bundle(out: Path, action: str, h: int = 64, w: int = 64, view: str = "camera") -> Path:
    """A real ONNX bundle whose graph ignores the image and always prefers ``action`` (zero weights, fixed bias)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    out.mkdir(parents=True, exist_ok=True)
    bias = np.zeros(len(ACTIONS), np.float32)
    bias[action_id(action)] = 5.0
    graph = helper.make_graph(
        [helper.make_node("Flatten", ["image"], ["flat"], axis=1),
         helper.make_node("MatMul", ["flat", "W"], ["mm"]),
         helper.make_node("Add", ["mm", "b"], ["logits"]),
         helper.make_node("Softmax", ["logits"], ["probs"], axis=1)],
        f"always_{action}",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 1, h, w])],
        [helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["N", len(ACTIONS)])],
        initializer=[numpy_helper.from_array(np.zeros((h * w, len(ACTIONS)), np.float32), "W"),
                     numpy_helper.from_array(bias, "b")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, out / "model.onnx")
    atomic_write_json(
        out / "manifest.json",
        {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": f"always-{action}",
            "kind": "onnx",
            "precision": "fp32",
            "classes": list(ACTIONS),
            "image_spec": ImageSpec(h, w, view=view).to_dict(),
            "input": {"name": "image", "shape": [None, 1, h, w], "dtype": "float32", "layout": "NCHW"},
            "output": {"name": "probs", "shape": [None, len(ACTIONS)]},
            "preprocessing": {"inside_graph": True, "steps": []},
            "artifacts": [artifact_entry(out, "model.onnx", "policy", "onnx", precision="fp32")],
            "parity": {},
            "tools": {"onnx": onnx.__version__},
            "source": {"test": f"always {action}"},
        },
    )
    return out


@pytest.fixture(scope="module")
def suite():
    return turning_routes(2)


def run(tmp_path, suite, workers=1, **cfg):
    cfg.setdefault("plots", False)
    return evaluate(suite, RunConfig(suite=suite.name, **cfg), tmp_path / f"out-{workers}", workers=workers)


def test_expert_passes_the_tiny_suite(tmp_path, suite):
    res = run(tmp_path, suite, expert=True, plots=True)
    agg = res["aggregate"]
    assert agg["success_rate_pct"] == 100.0, res["episodes"]
    assert agg["collisions"] == 0 and agg["red_lights"] == 0
    assert all(e["completion_pct"] > 95 and e["termination"] == "goal" for e in res["episodes"])
    out = tmp_path / "out-1"
    assert json.loads((out / "results.json").read_text())["aggregate"] == agg
    assert "success rate" in (out / "summary.md").read_text()
    assert sorted(p.name for p in (out / "maps").glob("*.png")) == sorted(f"{c.id}.png" for c in suite.cases)


def test_a_bundle_is_driven_on_its_own_image_spec(tmp_path, suite):
    """A bev-trained bundle run through the API with no image spec given still sees bev images."""
    from edgebc.simharness.judge.evaluate import env_kwargs
    from edgebc.simharness.judge.suite import make_env

    b = constant_bundle(tmp_path / "bev", "stop", view="bev")
    cfg = RunConfig(bundle=str(b), plots=False)
    env = make_env(suite.cases[0], **env_kwargs(cfg))
    try:
        assert env.image_spec.view == "bev"
    finally:
        env.close()
    res = evaluate(Suite("one", suite.cases[:1]), cfg, tmp_path / "out-bev")
    assert res["config"]["image_spec"]["view"] == "bev"
    assert RunConfig(expert=True).image_spec == {}  # the expert alone may use the env's default view


def test_always_stop_is_blocked_without_progress(tmp_path, suite):
    b = constant_bundle(tmp_path / "stop", "stop")
    res = run(tmp_path, suite, bundle=str(b))
    for e in res["episodes"]:
        assert not e["success"]
        assert e["termination"] in ("blocked", "timeout")
        assert e["completion_pct"] < 5 and e["driving_score"] < 5


def test_always_forward_leaves_the_road_or_crashes(tmp_path, suite):
    b = constant_bundle(tmp_path / "fwd", "forward")
    res = run(tmp_path, suite, bundle=str(b))
    assert res["aggregate"]["success_rate_pct"] < 100
    failed = [e for e in res["episodes"] if not e["success"]]
    assert failed
    for e in failed:
        assert e["collisions_n"] > 0 or e["offroad_pct"] > 0 or e["termination"] == "deviation", e
        assert e["driving_score"] < 100


def test_results_do_not_depend_on_worker_count(tmp_path, suite):
    b = constant_bundle(tmp_path / "fwd", "forward")
    one = run(tmp_path, suite, workers=1, bundle=str(b), latency_ms=45.0)
    two = run(tmp_path, suite, workers=2, bundle=str(b), latency_ms=45.0)
    assert two["timing"]["workers"] == 2
    assert one["episodes"] == two["episodes"]
    assert one["aggregate"] == two["aggregate"]


def test_cli_writes_outputs_and_video(tmp_path, suite):
    import cv2

    s = suite.save(tmp_path / "suite.json")
    assert main(["--expert", "--suite", str(s), "--workers", "1", "--video", "--out", str(tmp_path / "cli")]) == 0
    res = json.loads((tmp_path / "cli" / "results.json").read_text())
    assert res["config"]["expert"] and len(res["episodes"]) == len(suite)
    for e in res["episodes"]:
        cap = cv2.VideoCapture(str(tmp_path / "cli" / "videos" / f"{e['id']}.mp4"))
        assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == e["steps"] + 1
        assert (tmp_path / "cli" / "maps" / f"{e['id']}.png").stat().st_size > 10_000


def test_save_suite_pins_the_default_routes(tmp_path):
    s = tmp_path / "suite.json"
    assert main(["--save-suite", str(s), "--routes", "2", "--town-seed", str(TOWN_SEED)]) == 0
    saved = Suite.load(s)
    assert [c.town_seed for c in saved.cases] == [TOWN_SEED, TOWN_SEED]
    assert all(c.start is not None and c.goal is not None for c in saved.cases)
    assert saved.cases[0].reset_options()["route"][0] == saved.cases[0].start


def test_latency_in_the_loop_costs_tracking(tmp_path, suite):
    prompt = run(tmp_path, suite, expert=True, latency_ms=0.0)
    late = run(tmp_path / "late", suite, expert=True, latency_ms=1000.0)
    dev = lambda res: sum(e["lateral_dev_max_m"] for e in res["episodes"])  # noqa: E731
    assert dev(late) > 2 * dev(prompt)
    assert late["aggregate"]["driving_score_mean"] < prompt["aggregate"]["driving_score_mean"]


def test_profile_sets_latency_and_control_rate(tmp_path, suite):
    from edgebc.runtime.device import load_profile

    prof = load_profile("cpu-2core")
    s = suite.save(tmp_path / "suite.json")
    assert (
        main(
            [
                "--expert",
                "--suite",
                str(s),
                "--profile",
                "cpu-2core",
                "--workers",
                "1",
                "--no-plots",
                "--out",
                str(tmp_path / "prof"),
            ]
        )
        == 0
    )
    cfg = json.loads((tmp_path / "prof" / "results.json").read_text())["config"]
    assert cfg["latency_ms"] == pytest.approx(prof.budget.latency_p99_ms)
    assert cfg["control_hz"] == pytest.approx(prof.budget.control_rate_hz)
    assert not (tmp_path / "prof" / "maps").exists()


@pytest.mark.parametrize("sees", ["truth", "tracks"])
def test_results_with_actors_do_not_depend_on_worker_count(tmp_path, sees):
    """Background traffic, a scenario and the camera perception (the suite's default with actors) are drawn
    from each episode's seed: the same motion on any worker. With ``tracks`` the expert drives on what the
    perception reports, so a perception that depended on the worker would change the episodes."""
    from edgebc.simharness.judge.suite import default_suite

    s = default_suite(2, scenarios="lead_vehicle_brake", traffic="light", routes_per_town=2)
    assert all(c.yield_cue == "perceived" and c.perception["fov_deg"] == 120.0 for c in s.cases)
    one = run(tmp_path, s, workers=1, expert=True, expert_sees=sees, max_time_s=15.0)
    two = run(tmp_path, s, workers=2, expert=True, expert_sees=sees, max_time_s=15.0)
    assert [e["scenario_status"] for e in one["episodes"]] == ["triggered", "triggered"]
    assert one["episodes"] == two["episodes"] and one["aggregate"] == two["aggregate"]
