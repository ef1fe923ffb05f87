"""The /ws/drive protocol of edge-serve --teleop without a browser: Starlette's TestClient.

Bad messages get an error and the drive keeps stepping; the token, the origin check, the cap on drives and
the idle timeout refuse or end drives; a recorded drive is a dataset edge-train loads; /act keeps answering.
"""
from __future__ import annotations

import json
import time

import pytest

pytest.importorskip("pybullet", reason="edge-serve --teleop needs the simulator (pip install 'edgebc[sim]')")

from starlette.testclient import WebSocketDenialResponse  # noqa: E402
from starlette.websockets import WebSocketDisconnect  # noqa: E402

from edgebc.runtime.dataset import load_dataset  # noqa: E402
from edgebc.serve.app import create_app, main  # noqa: E402
from edgebc.testing.serveproc import local_client  # noqa: E402

#: A straight 30 m stretch of the tiny T-junction town's eastbound lane.
STRAIGHT = {"town": "t_junction", "start": [-45.0, -1.75], "goal": [-15.0, -1.75]}
FAST = {"max_drives": 2, "idle_s": 30.0, "control_hz": 20.0}


def hello(**kw) -> str:
    return json.dumps({"type": "hello", **STRAIGHT, **kw})


def next_state(ws, limit: int = 40) -> dict:
    """The next state message (and check the binary frame after it); other messages are skipped."""
    for _ in range(limit):
        m = json.loads(ws.receive_text())
        if m["type"] == "state":
            frame = ws.receive_bytes()
            assert len(frame) == 64 * 64
            return m
    raise AssertionError(f"no state message in {limit} messages")


def next_of(ws, kind: str, limit: int = 60) -> dict:
    for _ in range(limit):
        m = ws.receive()
        if m.get("text"):
            d = json.loads(m["text"])
            if d["type"] == kind:
                return d
    raise AssertionError(f"no {kind} message in {limit} messages")


@pytest.fixture(scope="module")
def rec_app(toy_bundle, tmp_path_factory):
    rec = tmp_path_factory.mktemp("teleop") / "rec"
    app = create_app(toy_bundle, record_dir=rec, teleop=FAST)
    with local_client(app) as c:
        yield c, rec


def test_ready_then_a_state_and_frame_every_step(rec_app):
    client, _ = rec_app
    with client.websocket_connect("ws://localhost/ws/drive") as ws:
        ws.send_text(hello(mode="policy"))
        ready = json.loads(ws.receive_text())
        assert ready["type"] == "ready" and ready["frame"] == {"shape": [64, 64], "dtype": "uint8"}
        assert len(ready["route"]) >= 2 and ready["town"]["roads"]
        steps = [next_state(ws)["step"] for _ in range(5)]
        assert steps == sorted(steps) and steps[-1] >= 5
        s = next_state(ws)
        assert s["source"] == "policy" and set(s["policy"]["probs"]) == {"forward", "left", "right", "stop"}


def test_bad_messages_get_an_error_and_the_drive_keeps_running(rec_app):
    client, _ = rec_app
    with client.websocket_connect("ws://localhost/ws/drive") as ws:
        ws.send_text(hello())
        assert json.loads(ws.receive_text())["type"] == "ready"
        cases = {
            "not json": "bad_json",
            json.dumps({"type": "teleport"}): "bad_message",
            json.dumps({"type": "mode", "mode": "autopilot"}): "bad_message",
            json.dumps({"type": "input", "action": "jump"}): "unknown_action",
            json.dumps({"type": "estop"}): "bad_message",
            json.dumps({"type": "hello"}): "already_started",
            json.dumps({"type": "reset", "town": "atlantis"}): "bad_route",
        }
        for text, code in cases.items():
            ws.send_text(text)
            err = next_of(ws, "error")
            assert err["error"] == code, (text, err)
            assert next_state(ws)["type"] == "state"  # still driving
        ws.send_bytes(b"\x00\x01")
        assert next_of(ws, "error")["error"] == "binary_not_accepted"
        before = next_state(ws)["step"]
        assert next_state(ws)["step"] > before
        # /act keeps answering while the drive runs
        r = client.post("/act", content=ready_png(), headers={"content-type": "image/png"})
        assert r.status_code == 200


def ready_png() -> bytes:
    import cv2
    import numpy as np

    img = np.zeros((64, 64), np.uint8)
    cv2.line(img, (32, 63), (32, 10), 255, 2)
    return cv2.imencode(".png", img)[1].tobytes()


def test_the_first_message_must_be_a_hello(rec_app):
    client, _ = rec_app
    with client.websocket_connect("ws://localhost/ws/drive") as ws:
        ws.send_text(json.dumps({"type": "ping"}))
        assert json.loads(ws.receive_text())["error"] == "hello_first"
        with pytest.raises(WebSocketDisconnect) as e:
            ws.receive_text()
        assert e.value.code == 4400


def test_human_mode_recording_is_a_dataset_edge_train_loads(rec_app):
    client, rec = rec_app
    with client.websocket_connect("ws://localhost/ws/drive") as ws:
        ws.send_text(hello(mode="human"))
        json.loads(ws.receive_text())
        s = next_state(ws)
        assert s["applied"] == "stop" and s["source"] == "human" and not s["recorded"]  # nothing held: stands still
        ws.send_text(json.dumps({"type": "record", "on": True}))
        ws.send_text(json.dumps({"type": "input", "action": "forward", "seq": 7}))
        s = next_state(ws)
        while s["ack"] != 7:
            s = next_state(ws)
        for _ in range(4):
            s = next_state(ws)
        assert s["applied"] == "forward" and s["recorded"] and s["speed"] > 0
        ws.send_text(json.dumps({"type": "input", "action": None, "seq": 8}))
        while s["ack"] != 8:
            s = next_state(ws)
        s = next_state(ws)
        assert not s["recorded"]  # released: not a demonstration
        total = s["recorded_total"]
    ds = load_dataset(rec)
    assert len(ds) >= total >= 4
    assert ds.class_counts()["forward"] >= 4
    assert all(str(e).startswith("teleop-") for e in ds.episodes)
    from edgebc.bc.data import load_training_data

    data = load_training_data(rec)
    assert len(data) == len(ds)


def test_estop_wins_over_every_mode(rec_app):
    client, _ = rec_app
    with client.websocket_connect("ws://localhost/ws/drive") as ws:
        ws.send_text(hello(mode="policy"))
        json.loads(ws.receive_text())
        for _ in range(15):
            s = next_state(ws)
        assert s["speed"] > 1.0
        ws.send_text(json.dumps({"type": "estop", "on": True}))
        ws.send_text(json.dumps({"type": "mode", "mode": "human"}))
        ws.send_text(json.dumps({"type": "input", "action": "forward", "seq": 1}))
        for _ in range(40):
            s = next_state(ws)
            if s["ack"] == 1 and s["speed"] < 0.05:
                break
        assert s["applied"] == "stop" and s["source"] == "estop" and s["speed"] < 0.05


def test_token_goes_in_hello(toy_bundle):
    with local_client(create_app(toy_bundle, token="s3cret", teleop=FAST)) as client:
        for bad in ({}, {"token": "wrong"}):
            with client.websocket_connect("ws://localhost/ws/drive") as ws:
                ws.send_text(hello(**bad))
                err = json.loads(ws.receive_text())
                assert err["error"] == "unauthorized" and err["status"] == 401
                with pytest.raises(WebSocketDisconnect) as e:
                    ws.receive_text()
                assert e.value.code == 4401
        with client.websocket_connect("ws://localhost/ws/drive") as ws:
            ws.send_text(hello(token="s3cret"))
            assert json.loads(ws.receive_text())["type"] == "ready"
        assert client.get("/teleop/status").json()["token_required"] is True


def test_foreign_origin_is_refused_and_allowed_origins_pass(toy_bundle):
    app = create_app(toy_bundle, cors_origins=["http://frontend.test"], teleop=FAST)
    with local_client(app) as client:
        with pytest.raises(WebSocketDenialResponse) as e:
            with client.websocket_connect("ws://localhost/ws/drive", headers={"origin": "http://evil.test"}):
                pass
        assert e.value.status_code == 403 and "origin" in e.value.text and e.value.text.count("\n") == 1
        for origin in ("http://frontend.test", "http://localhost"):
            with client.websocket_connect("ws://localhost/ws/drive", headers={"origin": origin}) as ws:
                ws.send_text(hello())
                assert json.loads(ws.receive_text())["type"] == "ready"


def test_cap_on_drives_is_a_one_line_503_and_a_closed_tab_frees_its_slot(toy_bundle):
    app = create_app(toy_bundle, teleop={**FAST, "max_drives": 1})
    with local_client(app) as client:
        with client.websocket_connect("ws://localhost/ws/drive") as ws:
            ws.send_text(hello())
            json.loads(ws.receive_text())
            with pytest.raises(WebSocketDenialResponse) as e:
                with client.websocket_connect("ws://localhost/ws/drive"):
                    pass
            assert e.value.status_code == 503 and "--max-drives" in e.value.text
            assert e.value.text.count("\n") == 1
            assert client.get("/teleop/status").json()["drives"] == 1
        deadline = time.monotonic() + 5
        while client.get("/teleop/status").json()["drives"] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert client.get("/teleop/status").json()["drives"] == 0
        with client.websocket_connect("ws://localhost/ws/drive") as ws:
            ws.send_text(hello())
            assert json.loads(ws.receive_text())["type"] == "ready"


def test_an_idle_drive_ends(toy_bundle):
    with local_client(create_app(toy_bundle, teleop={**FAST, "idle_s": 0.5})) as client:
        with client.websocket_connect("ws://localhost/ws/drive") as ws:
            ws.send_text(hello())
            ended = next_of(ws, "ended")
            assert ended["reason"] == "idle"
        assert client.get("/teleop/status").json()["drives"] == 0


def test_record_without_a_record_dir_is_refused(toy_bundle):
    with local_client(create_app(toy_bundle, teleop=FAST)) as client:
        with client.websocket_connect("ws://localhost/ws/drive") as ws:
            ws.send_text(hello())
            assert json.loads(ws.receive_text())["recording_available"] is False
            ws.send_text(json.dumps({"type": "record", "on": True}))
            assert next_of(ws, "error")["error"] == "recording_disabled"
            assert next_state(ws)["type"] == "state"


def test_without_teleop_there_is_no_page(toy_bundle):
    with local_client(create_app(toy_bundle)) as client:
        assert client.get("/").status_code == 404
        with pytest.raises(WebSocketDisconnect):
            with client.websocket_connect("ws://localhost/ws/drive") as ws:
                ws.receive_text()


def test_bad_teleop_flags_are_one_line_errors(toy_bundle, capsys):
    assert main([str(toy_bundle), "--teleop", "--max-drives", "0"]) == 2
    err = capsys.readouterr().err
    assert "--max-drives" in err and "Traceback" not in err and err.count("\n") == 1


def test_teleop_without_the_simulator_is_a_one_line_error(toy_bundle, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "edgebc.simharness.teleop", None)  # as if edgebc[sim] were not installed
    assert main([str(toy_bundle), "--teleop", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "pip install 'edgebc[sim]'" in err and "Traceback" not in err and err.count("\n") == 1
