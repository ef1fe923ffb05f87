"""edge-serve's uvicorn set-up on a real loopback socket, in a thread of the test process: what only a real
connection shows (a stalled client, a blocked event loop, a connection kept after an error)."""
from __future__ import annotations

import errno
import http.client
import socket
import threading
import time

import cv2
import httpx
import numpy as np
from fastapi import FastAPI, WebSocket

from edgebc.serve.app import create_app
from edgebc.testing.serveproc import running_app


def _png(img: np.ndarray) -> bytes:
    return cv2.imencode(".png", img)[1].tobytes()


GOOD = _png(np.zeros((64, 64), np.uint8))
PNG_TYPE = {"content-type": "image/png"}


def _hostport(url: str) -> tuple[str, int]:
    host, port = url.removeprefix("http://").split(":")
    return host, int(port)


def test_a_big_declared_image_does_not_stall_other_requests(toy_bundle):
    # A 4096x4096 RGB PNG is ~57 kB on the wire (below the inline body size) but ~250 ms to decode and
    # resize. On the event loop it would hold up every other request for that long.
    stripes = np.zeros((4096, 4096, 3), np.uint8)
    stripes[::7] = 200
    big = _png(stripes)
    assert len(big) < 64_000
    app = create_app(toy_bundle, max_image_pixels=4096 * 4096)
    with running_app(app) as url, httpx.Client(base_url=url, timeout=10) as good, httpx.Client(
        base_url=url, timeout=30
    ) as bad:
        assert good.post("/act", content=GOOD, headers=PNG_TYPE).status_code == 200
        done = threading.Event()
        window: list[float] = []

        def send_bad() -> None:
            t0 = time.perf_counter()
            r = bad.post("/act", content=big, params={"resize": "true"}, headers=PNG_TYPE)
            window.extend([t0, time.perf_counter()])
            assert r.status_code == 200, r.text
            done.set()

        thread = threading.Thread(target=send_bad)
        thread.start()
        answered = []  # (finished at, latency) of each good request
        while not done.is_set():
            t0 = time.perf_counter()
            assert good.post("/act", content=GOOD, headers=PNG_TYPE).status_code == 200
            answered.append((time.perf_counter(), time.perf_counter() - t0))
        thread.join()
    during = [lat for t, lat in answered if window[0] < t < window[1]]
    # Generous bounds, not timing targets: with the decode on the loop, at most one or two good requests
    # finish while the big one is in flight, and each waits for the whole decode.
    assert len(during) >= 5, (len(during), window[1] - window[0])
    assert sorted(during)[len(during) // 2] < (window[1] - window[0]) / 4, during


def test_a_stalled_request_head_is_closed(toy_bundle):
    with running_app(create_app(toy_bundle), head_timeout=0.5) as url:
        silent = socket.create_connection(_hostport(url), timeout=10)  # sends nothing at all
        trickle = socket.create_connection(_hostport(url), timeout=10)  # slowloris: a byte now and then
        t0 = time.monotonic()
        closed_at = {}
        head = b"POST /act HTTP/1.1\r\nHost: localhost\r\nContent-Type: image/png\r\n"
        trickle.setblocking(False)
        for i in range(60):  # up to 6 s of trickling, far past the deadline
            try:
                trickle.send(head[i : i + 1])
                if trickle.recv(1) == b"":
                    closed_at["trickle"] = time.monotonic() - t0
                    break
            except BlockingIOError:
                pass
            except (ConnectionResetError, BrokenPipeError):
                closed_at["trickle"] = time.monotonic() - t0
                break
            time.sleep(0.1)
        assert silent.recv(1) == b""  # closed by the server, well within the socket's 10 s timeout
        closed_at["silent"] = time.monotonic() - t0
        silent.close(), trickle.close()
        assert set(closed_at) == {"silent", "trickle"} and max(closed_at.values()) < 5, closed_at
        with httpx.Client(base_url=url, timeout=10) as c:  # and the server still serves
            assert c.post("/act", content=GOOD, headers=PNG_TYPE).status_code == 200


def test_a_stalled_body_gets_408_and_the_connection_is_closed(toy_bundle):
    with running_app(create_app(toy_bundle, body_timeout=0.5), head_timeout=5) as url:
        with socket.create_connection(_hostport(url), timeout=10) as s:
            t0 = time.monotonic()
            s.sendall(b"POST /act HTTP/1.1\r\nHost: localhost\r\nContent-Type: image/png\r\n"
                      b"Content-Length: 5000\r\n\r\n" + GOOD[:100])
            data = b""
            while chunk := s.recv(4096):  # read until the server closes
                data += chunk
            elapsed = time.monotonic() - t0
        assert data.startswith(b"HTTP/1.1 408"), data[:200]
        assert b'"error":"body_timeout"' in data and elapsed < 5, elapsed


def test_disk_full_is_507_and_the_connection_stays_usable(toy_bundle, tmp_path, monkeypatch):
    import edgebc.serve.recorder as recorder

    real = recorder.atomic_write_bytes
    full = {"on": True}

    def write(path, data):
        if full["on"]:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, data)

    monkeypatch.setattr(recorder, "atomic_write_bytes", write)
    with running_app(create_app(toy_bundle, record_dir=tmp_path / "rec")) as url:
        conn = http.client.HTTPConnection(*_hostport(url), timeout=10)
        conn.request("POST", "/demonstrations?action=left", body=GOOD, headers=PNG_TYPE)
        r = conn.getresponse()
        body = r.read().decode()
        assert r.status == 507 and '"error":"insufficient_storage"' in body and "full" in body, body
        assert not r.will_close
        sock = conn.sock
        full["on"] = False
        conn.request("POST", "/demonstrations?action=left", body=GOOD, headers=PNG_TYPE)
        r = conn.getresponse()
        assert r.status == 201, r.read()
        assert conn.sock is sock  # the same connection answered
        r.read()
        conn.close()


def test_an_open_websocket_outlives_the_head_deadline():
    """The head deadline is for request heads: once a connection is upgraded to a WebSocket (a teleop
    drive), it must not be closed when the deadline would have fired."""
    import asyncio

    import websockets

    app = FastAPI()

    @app.websocket("/echo")
    async def echo(ws: WebSocket):
        await ws.accept()
        while True:
            await ws.send_text(await ws.receive_text())

    async def talk(url: str) -> list[str]:
        async with websockets.connect(url.replace("http://", "ws://") + "/echo") as ws:
            got = []
            for k in range(4):  # 4 x 0.3 s: past the 0.5 s head deadline
                await ws.send(f"m{k}")
                got.append(await ws.recv())
                await asyncio.sleep(0.3)
            return got

    with running_app(app, head_timeout=0.5) as url:
        assert asyncio.run(talk(url)) == ["m0", "m1", "m2", "m3"]
