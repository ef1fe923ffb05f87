"""A real `edge-serve` process on a free loopback port, for the server tests and the load benchmark."""
from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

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
