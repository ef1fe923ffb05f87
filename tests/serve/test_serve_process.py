"""The real thing: `edge-serve` as a uvicorn subprocess on a free loopback port, and its CLI errors."""
from __future__ import annotations

import signal
import socket
import subprocess

import cv2
import httpx
import numpy as np
import pytest

from edgebc.testing.serveproc import EDGE_SERVE, free_port, start_server, stop_server


def _png(x: int) -> bytes:
    img = np.zeros((64, 64), np.uint8)
    cv2.line(img, (32, 63), (x, 20), 255, 2)
    return cv2.imencode(".png", img)[1].tobytes()


def test_real_uvicorn_process_serves_refuses_and_recovers(toy_bundle, tmp_path):
    import os

    env = {**os.environ, "EDGEBC_API_TOKEN": "tok"}
    proc, url = start_server(toy_bundle, "--max-body-bytes", "50000", "--record-dir", str(tmp_path / "rec"), env=env)
    try:
        auth = {"authorization": "Bearer tok"}
        with httpx.Client(base_url=url, timeout=10) as c:
            r = c.post("/act", content=_png(2), headers={"content-type": "image/png", **auth})
            assert r.status_code == 200 and r.json()["action"] == "left"
            # The token comes from EDGEBC_API_TOKEN when --token is not given.
            assert c.post("/act", content=_png(2), headers={"content-type": "image/png"}).status_code == 401

            # A chunked body has no Content-Length: the limit must hold while it streams in.
            def chunks():
                for _ in range(100):
                    yield b"\0" * 10_000

            r = c.post("/act", content=chunks(), headers={"content-type": "application/octet-stream",
                                                          "x-image-shape": "1000x1000", **auth})
            assert r.status_code == 413 and r.json()["error"] == "body_too_large"
            r = c.post("/act", content=b"\0" * 60_000, headers={"content-type": "application/octet-stream", **auth})
            assert r.status_code == 413

            r = c.post("/demonstrations", content=_png(61), params={"action": "right", "session_id": "op1"},
                       headers={"content-type": "image/png", **auth})
            assert r.status_code == 201, r.text

        # A client that promises more body than it sends and hangs up must not take the server down.
        with socket.create_connection(("127.0.0.1", int(url.rsplit(":", 1)[1])), timeout=5) as s:
            s.sendall(b"POST /act HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer tok\r\n"
                      b"Content-Type: image/png\r\nContent-Length: 5000\r\n\r\n" + _png(2)[:100])
        with httpx.Client(base_url=url, timeout=10) as c:
            r = c.post("/act", content=_png(61), headers={"content-type": "image/png", **auth})
            assert r.status_code == 200 and r.json()["action"] == "right"
            metrics = c.get("/metrics").text
            assert 'route="/act",status="413"' in metrics
    finally:
        rc = stop_server(proc)
    # uvicorn shuts down gracefully, then re-raises SIGTERM so the exit status says what stopped it.
    err = proc.stderr.read()
    assert rc in (0, -signal.SIGTERM), err
    assert "Traceback" not in err
    from edgebc.runtime.dataset import load_dataset

    assert load_dataset(tmp_path / "rec", progress=False).actions.tolist() == [2]


@pytest.mark.parametrize("make_bad", ["missing", "corrupt"])
def test_bad_bundle_is_one_line_exit_2_before_binding(toy_bundle, tmp_path, make_bad):
    import shutil

    bundle = tmp_path / "bundle"
    if make_bad == "corrupt":
        shutil.copytree(toy_bundle, bundle)
        (bundle / "model.onnx").write_bytes(b"not a model")
    port = free_port()
    r = subprocess.run([*EDGE_SERVE, str(bundle), "--port", str(port)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("edge-serve: error:") and str(bundle) in lines[0]
    with socket.socket() as s:  # nothing was bound
        assert s.connect_ex(("127.0.0.1", port)) != 0


def test_help_shows_loopback_default():
    r = subprocess.run([*EDGE_SERVE, "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    assert "127.0.0.1" in r.stdout and "--record-dir" in r.stdout and "--max-body-bytes" in r.stdout


def test_workers_serve_from_several_processes_with_the_parents_config(toy_bundle, tmp_path):
    import os

    import psutil

    env = {**os.environ, "EDGEBC_API_TOKEN": "tok2"}
    proc, url = start_server(toy_bundle, "--workers", "2", "--record-dir", str(tmp_path / "rec"), env=env)
    try:
        assert len(psutil.Process(proc.pid).children()) >= 2  # uvicorn's worker processes
        with httpx.Client(base_url=url, timeout=10) as c:
            for _ in range(6):  # new connections, so more than one worker is likely to answer
                r = c.post(
                    "/act",
                    content=_png(61),
                    headers={"content-type": "image/png", "authorization": "Bearer tok2", "connection": "close"},
                )
                assert r.status_code == 200 and r.json()["action"] == "right"
            assert c.post("/act", content=_png(61), headers={"content-type": "image/png"}).status_code == 401
    finally:
        stop_server(proc)
