"""A private Ray cluster (``ray start --head``) on free ports, for the Ray backend's tests and benchmark.

The head runs with ``--block`` in its own process group, and ``stop`` ends that group only: ``ray stop``
would also end any other Ray cluster on a shared host.
"""
from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator

RAY = Path(sys.executable).with_name("ray")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _node_ip() -> str:
    from ray.util import get_node_ip_address

    return get_node_ip_address()


@contextlib.contextmanager
def ray_cluster(num_cpus: int = 2, timeout: float = 90.0) -> Iterator[str]:
    """Start a one-node Ray cluster with ``num_cpus`` CPUs and yield its address; stop it on exit."""
    port = _free_port()
    ports = {flag: str(_free_port()) for flag in (
        "--ray-client-server-port", "--node-manager-port", "--object-manager-port", "--metrics-export-port",
        "--dashboard-agent-listen-port", "--dashboard-agent-grpc-port", "--runtime-env-agent-port",
        "--dashboard-port")}
    cmd = [str(RAY), "start", "--head", "--block", "--num-cpus", str(num_cpus), "--port", str(port),
           "--include-dashboard=false", "--disable-usage-stats", "--object-store-memory", str(200 * 2**20),
           *[x for kv in ports.items() for x in kv]]
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env=env, text=True)
    address = f"{_node_ip()}:{port}"
    try:
        deadline = time.monotonic() + timeout
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"ray start exited with {proc.returncode}: {proc.stderr.read()[-2000:]}")
            with contextlib.suppress(OSError), socket.create_connection((address.split(":")[0], port), 0.5):
                break
            if time.monotonic() > deadline:
                raise RuntimeError("ray start did not open its port in time")
            time.sleep(0.5)
        yield address
    finally:
        stop(proc)
        _forget(address)


def _forget(address: str) -> None:
    """Drop the head's address from Ray's "current cluster" file (``ray stop`` would), so a later
    ``--ray-address auto`` does not find this stopped cluster."""
    import tempfile

    current = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
    with contextlib.suppress(OSError):
        if current.read_text().strip() == address:
            current.unlink()


def stop(proc: subprocess.Popen, grace: float = 5.0) -> None:
    """End the cluster's process group: SIGTERM, then SIGKILL for whatever is left after ``grace`` seconds."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    deadline = time.monotonic() + grace
    while time.monotonic() < deadline and _group_alive(proc.pid):
        time.sleep(0.3)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(5)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    # zombies still count for killpg(0); the group is done when only zombies are left
    out = subprocess.run(["ps", "-o", "stat=", "-g", str(pgid)], capture_output=True, text=True).stdout.split()
    return any(not s.startswith("Z") for s in out)


def die_once(worker, x: int) -> int:
    """A pool task that kills its worker process the first time it meets task 1 (a marker file in the folder
    ``worker.state`` remembers), then returns ``10 * x``: for the test that a dead worker's task is retried.
    It lives here, not in the test, because Ray workers import task functions by module name."""
    marker = Path(worker.state) / f"died-{x}"
    if x == 1 and not marker.exists():
        marker.write_text("")
        os._exit(1)
    return x * 10


def folder_state(arg, files):
    return arg
