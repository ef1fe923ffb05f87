"""edge-serve on a free loopback port for the server tests and the load benchmark: a real process, or the
uvicorn set-up in a thread of this process; and a TestClient that names the server as loopback."""
from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

import httpx

# The installed console script when there is one (what users run), else the module.
_SCRIPT = Path(sys.executable).with_name("edge-serve")
EDGE_SERVE = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "edgebc.serve.app"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(bundle: Path, *args: str, env: dict | None = None, stdout=subprocess.PIPE,
                 timeout: float = 60.0) -> tuple[subprocess.Popen, str]:
    """Start ``edge-serve BUNDLE --port P ARGS`` and return (process, base URL) once /healthz answers."""
    port = free_port()
    proc = subprocess.Popen([*EDGE_SERVE, str(bundle), "--port", str(port), *args],
                            stdout=stdout, stderr=subprocess.PIPE, text=True, env=env)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"edge-serve exited {proc.returncode}: {proc.stderr.read()}")
        try:
            if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                return proc, url
        except httpx.TransportError:
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError(f"edge-serve did not answer /healthz within {timeout:g} s")


def stop_server(proc: subprocess.Popen) -> int:
    """SIGTERM, then a kill if it has not stopped within 15 s; returns the exit status."""
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def local_client(app, **kwargs):
    """FastAPI's TestClient addressed as http://localhost: a server without a token answers loopback names only."""
    from fastapi.testclient import TestClient

    return TestClient(app, base_url="http://localhost", **kwargs)


@contextlib.contextmanager
def running_app(app, **config) -> Iterator[str]:
    """Serve ``app`` with edge-serve's uvicorn set-up on a free loopback port in a thread of this process
    (so a test can monkeypatch it); yields the base URL. ``config``: ServerConfig options, e.g. head_timeout."""
    import uvicorn

    from edgebc.serve.server import ServerConfig

    port = free_port()
    server = uvicorn.Server(ServerConfig(app, host="127.0.0.1", port=port, log_level="warning", **config))
    thread = threading.Thread(target=server.run, name="test-uvicorn", daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("in-process edge-serve did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=15)
