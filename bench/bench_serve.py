"""edge-serve under load: requests/s and p50/p99 latency of POST /act at concurrency 1, 8 and 32.

A real `edge-serve` uvicorn process on a free 127.0.0.1 port (loopback only), PNG bodies of
synthetic path images, an asyncio httpx load generator bounded in request count and in time.
Target: >= 500 req/s and p99 <= 10 ms at concurrency 8 on 2 cores, zero errors.

Then the same load at concurrency 8 beside one hostile client sending, back to back, a small PNG
that declares a big image (?resize=true): a 2048x2048 16-bit RGBA one (refused from its header)
and a 2048x2048 RGB one (decoded off the event loop). The good requests' p99 says whether such a
neighbour stalls them.

    python -m bench.bench_serve [--quick] [--bundle DIR] [--concurrency 1 8 32]
"""
from __future__ import annotations

import argparse
import asyncio
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

from bench.common import RESULTS, write_result
from edgebc.runtime.tables import markdown_table

ROOT = Path(__file__).resolve().parents[1]
TARGET = {"concurrency": 8, "min_rps": 500.0, "max_p99_ms": 10.0}


def _bodies(n: int = 64) -> list[bytes]:
    """PNG path images as a frontend would send them (edgebc.testing.synthpaths: the simulator's look, cheaply)."""
    import cv2

    from edgebc.testing.synthpaths import make_arrays

    images, _ = make_arrays(n, seed=7)
    return [cv2.imencode(".png", img)[1].tobytes() for img in images]


def _toy_bundle(where: Path) -> Path:
    from edgebc.testing.toybundle import write_toy_bundle

    return write_toy_bundle(where / "bundle")


def _uvicorn_impl() -> dict:
    """Which HTTP parser and event loop uvicorn's "auto" picks here (httptools/uvloop are much cheaper)."""
    import importlib.util

    return {"http": "httptools" if importlib.util.find_spec("httptools") else "h11",
            "loop": "uvloop" if importlib.util.find_spec("uvloop") else "asyncio"}


def start_server(bundle: Path, threads: int, workers: int = 1) -> tuple[subprocess.Popen, str]:
    from edgebc.testing.serveproc import start_server as spawn

    try:
        return spawn(bundle, "--host", "127.0.0.1", "--threads", str(threads), "--workers", str(workers),
                     stdout=subprocess.DEVNULL)
    except RuntimeError as e:
        raise SystemExit(str(e)) from None


def _summary(concurrency: int, count: int, latencies: list[float], errors: dict[str, int], wall: float) -> dict:
    from edgebc.runtime.profiler import latency_stats

    stats = latency_stats(np.asarray(latencies) * 1e3) if latencies else {}
    done = len(latencies) + sum(errors.values())

    def pct(key: str):
        return round(stats[key], 3) if stats else None

    return {
        "concurrency": concurrency,
        "requests": done,
        "ok": len(latencies),
        "errors": sum(errors.values()),
        "error_kinds": errors,
        "seconds": round(wall, 3),
        "rps": round(len(latencies) / wall, 1) if wall else 0.0,
        "p50_ms": pct("p50"),
        "p90_ms": pct("p90"),
        "p99_ms": pct("p99"),
        "max_ms": pct("max"),
        "time_capped": done < count,
    }


async def _load_httpx(url: str, bodies: list[bytes], concurrency: int, count: int, max_seconds: float) -> dict:
    """``count`` requests from ``concurrency`` httpx workers (or fewer if ``max_seconds`` runs out first)."""
    import httpx

    latencies: list[float] = []
    errors: dict[str, int] = {}
    issued = 0
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=10.0) as client:
        t_end = time.perf_counter() + max_seconds

        async def worker() -> None:
            nonlocal issued
            headers = {"content-type": "image/png"}
            while issued < count and time.perf_counter() < t_end:
                body = bodies[issued % len(bodies)]
                issued += 1
                t0 = time.perf_counter()
                try:
                    r = await client.post("/act", content=body, headers=headers)
                    ok, key = r.status_code == 200, str(r.status_code)
                except httpx.HTTPError as e:
                    ok, key = False, type(e).__name__
                if ok:
                    latencies.append(time.perf_counter() - t0)
                else:
                    errors[key] = errors.get(key, 0) + 1

        t0 = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(concurrency)))
        wall = time.perf_counter() - t0
    return _summary(concurrency, count, latencies, errors, wall)


async def _load_raw(url: str, bodies: list[bytes], concurrency: int, count: int, max_seconds: float) -> dict:
    """The same load from bare asyncio keep-alive connections: pre-built requests, a minimal response
    read. httpx costs about twice the server's CPU per request; on 2 shared cores that would measure
    the client. Every response is still checked (status 200, JSON with an action)."""
    host, port = url.removeprefix("http://").split(":")
    reqs = [
        (f"POST /act HTTP/1.1\r\nHost: {host}\r\nContent-Type: image/png\r\nContent-Length: {len(b)}\r\n\r\n").encode()
        + b
        for b in bodies
    ]
    latencies: list[float] = []
    errors: dict[str, int] = {}
    issued = 0
    t_end = time.perf_counter() + max_seconds

    async def worker() -> None:
        nonlocal issued
        try:
            reader, writer = await asyncio.wait_for(asyncio.open_connection(host, int(port)), 10)
        except (OSError, asyncio.TimeoutError) as e:
            errors[type(e).__name__] = errors.get(type(e).__name__, 0) + 1
            return
        try:
            while issued < count and time.perf_counter() < t_end:
                req = reqs[issued % len(reqs)]
                issued += 1
                t0 = time.perf_counter()
                try:
                    writer.write(req)
                    head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 10)
                    status = int(head[9:12])
                    length = int(head.lower().split(b"content-length:", 1)[1].split(b"\r\n", 1)[0])
                    body = await reader.readexactly(length)
                    ok, key = status == 200 and b'"action"' in body, str(status)
                except (OSError, asyncio.IncompleteReadError, asyncio.TimeoutError, IndexError, ValueError) as e:
                    errors[type(e).__name__] = errors.get(type(e).__name__, 0) + 1
                    return
                if ok:
                    latencies.append(time.perf_counter() - t0)
                else:
                    errors[key] = errors.get(key, 0) + 1
        finally:
            writer.close()

    t0 = time.perf_counter()
    await asyncio.gather(*(worker() for _ in range(concurrency)))
    return _summary(concurrency, count, latencies, errors, time.perf_counter() - t0)


CLIENTS = {"raw": _load_raw, "httpx": _load_httpx}


def _hostile_bodies() -> dict[str, bytes]:
    """Small PNGs declaring 2048x2048: one the server must refuse, one it must decode and resize."""
    import cv2

    stripes = np.zeros((2048, 2048, 3), np.uint8)
    stripes[::7] = 200
    return {
        "2048x2048 16-bit RGBA PNG (refused)": cv2.imencode(".png", np.zeros((2048, 2048, 4), np.uint16))[1].tobytes(),
        "2048x2048 RGB PNG (resized)": cv2.imencode(".png", stripes)[1].tobytes(),
    }


async def _with_hostile(url: str, bodies: list[bytes], hostile: bytes, count: int, max_seconds: float) -> dict:
    """The raw load at concurrency 8 while one more connection sends ``hostile`` with ?resize=true in a loop."""
    host, port = url.removeprefix("http://").split(":")
    req = (
        f"POST /act?resize=true HTTP/1.1\r\nHost: {host}\r\nContent-Type: image/png\r\n"
        f"Content-Length: {len(hostile)}\r\n\r\n"
    ).encode() + hostile
    stop = asyncio.Event()
    sent: dict[str, int] = {}

    async def neighbour() -> None:
        reader, writer = await asyncio.open_connection(host, int(port))
        try:
            while not stop.is_set():
                writer.write(req)
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 30)
                length = int(head.lower().split(b"content-length:", 1)[1].split(b"\r\n", 1)[0])
                await reader.readexactly(length)
                key = head[9:12].decode()
                sent[key] = sent.get(key, 0) + 1
        finally:
            writer.close()

    async def good() -> dict:
        await asyncio.sleep(0.05)  # the neighbour's first request is in flight
        try:
            return await _load_raw(url, bodies, TARGET["concurrency"], count, max_seconds)
        finally:
            stop.set()

    task = asyncio.create_task(neighbour())
    result = await good()
    await task
    return {**result, "hostile_responses": sent}


def _plot(levels: list[dict], path: Path) -> None:
    """req/s and p50/p99 against concurrency, the target marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cs = [lv["concurrency"] for lv in levels]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5))
    a.plot(cs, [lv["rps"] for lv in levels], "o-")
    a.axhline(TARGET["min_rps"], ls="--", c="grey", label=f">= {TARGET['min_rps']:g} req/s target")
    a.set(xscale="log", xlabel="concurrency", ylabel="req/s", title="POST /act throughput")
    a.set_xticks(cs, [str(c) for c in cs])
    for q in ("p50_ms", "p99_ms"):
        b.plot(cs, [lv[q] for lv in levels], "o-", label=q.removesuffix("_ms"))
    b.axhline(TARGET["max_p99_ms"], ls="--", c="grey", label=f"p99 <= {TARGET['max_p99_ms']:g} ms target")
    b.set(xscale="log", yscale="log", xlabel="concurrency", ylabel="latency ms", title="client-side latency")
    b.set_xticks(cs, [str(c) for c in cs])
    a.legend(fontsize=8), b.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    print(f"wrote {path}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bench.bench_serve",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--quick", action="store_true", help="smoke run: few requests per level")
    p.add_argument("--bundle", type=Path, default=None, help="bundle to serve (default: the torch-free toy bundle)")
    p.add_argument("--concurrency", type=int, nargs="+", default=[1, 8, 32])
    p.add_argument("--requests", type=int, default=None, help="requests per level (default 3000, quick 300)")
    p.add_argument("--max-seconds", type=float, default=None, help="time cap per level (default 30, quick 5)")
    p.add_argument("--threads", type=int, default=1, help="edge-serve --threads (onnxruntime intra-op)")
    p.add_argument("--workers", type=int, default=2, help="edge-serve --workers (server processes; one per core)")
    p.add_argument(
        "--client",
        choices=sorted(CLIENTS),
        default="raw",
        help="load generator: bare asyncio keep-alive sockets (cheap) or httpx.AsyncClient",
    )
    args = p.parse_args(argv)
    count = args.requests or (300 if args.quick else 3000)
    cap = args.max_seconds or (5.0 if args.quick else 30.0)

    with tempfile.TemporaryDirectory(prefix="bench_serve.") as tmp:
        bundle = args.bundle or _toy_bundle(Path(tmp))
        bodies = _bodies()
        proc, url = start_server(bundle, args.threads, args.workers)
        try:
            load = CLIENTS[args.client]
            asyncio.run(load(url, bodies, 4, min(100, count), cap))  # warm-up: connections, caches, first-call costs
            server, client = psutil.Process(proc.pid), psutil.Process()
            # With --workers > 1 the requests are served by uvicorn's child processes.
            servers = [server, *server.children(recursive=True)]

            def server_cpu() -> float:
                return sum(sum(p.cpu_times()[:2]) for p in servers)

            levels = []
            for c in args.concurrency:
                s0, c0 = server_cpu(), sum(client.cpu_times()[:2])
                lv = asyncio.run(load(url, bodies, c, count, cap))
                # CPU per request on each side: the figures a shared machine distorts least, and they
                # show how much of the 2 cores the load generator itself takes.
                n = max(1, lv["requests"])
                lv["server_cpu_ms_per_request"] = round((server_cpu() - s0) * 1e3 / n, 3)
                lv["client_cpu_ms_per_request"] = round((sum(client.cpu_times()[:2]) - c0) * 1e3 / n, 3)
                levels.append(lv)
            hostile = []
            if args.client == "raw":
                for name, body in _hostile_bodies().items():
                    lv = asyncio.run(_with_hostile(url, bodies, body, count, cap))
                    hostile.append({"hostile": name, "hostile_bytes": len(body), **lv})
        finally:
            from edgebc.testing.serveproc import stop_server

            stop_server(proc)

    at = next((lv for lv in levels if lv["concurrency"] == TARGET["concurrency"]), None)
    meets = (
        None
        if at is None
        else bool(
            at["errors"] == 0
            and at["rps"] >= TARGET["min_rps"]
            and at["p99_ms"] is not None
            and at["p99_ms"] <= TARGET["max_p99_ms"]
        )
    )
    keys = ("concurrency", "requests", "errors", "rps", "p50_ms", "p99_ms", "server_cpu_ms_per_request",
            "client_cpu_ms_per_request")
    header = ("concurrency", "requests", "errors", "req/s", "p50 ms", "p99 ms", "server CPU ms/req",
              "client CPU ms/req")
    print(markdown_table(header, [[lv[k] for k in keys] for lv in levels], align="r" * len(keys)))
    print(
        f"target at concurrency {TARGET['concurrency']} (>= {TARGET['min_rps']:g} req/s, p99 <= "
        f"{TARGET['max_p99_ms']:g} ms, "
        f"0 errors): {'met' if meets else 'NOT met' if meets is not None else 'not measured'}"
    )
    for h in hostile:
        print(
            f"beside a client sending a {h['hostile_bytes'] // 1000} kB {h['hostile']} ({h['hostile_responses']}): "
            f"{h['rps']} req/s, p50 {h['p50_ms']} ms, p99 {h['p99_ms']} ms, {h['errors']} errors"
        )
    plot = "serve_quick.png" if args.quick else "serve.png"  # a smoke run never overwrites the full run's plot
    _plot(levels, RESULTS / plot)
    write_result(
        "serve",
        {
            "quick": args.quick,
            "bundle": "toy (edgebc.testing.toybundle)" if args.bundle is None else str(args.bundle),
            "body": "PNG 64x64 synthetic path images",
            "server": {"threads": args.threads, "workers": args.workers, **_uvicorn_impl()},
            "client": {"raw": "asyncio streams, keep-alive", "httpx": "httpx.AsyncClient, keep-alive"}[args.client],
            "levels": levels,
            "with_hostile_neighbour": hostile,
            "target": TARGET,
            "meets_target": meets,
            "plot": f"bench/results/{plot}",
            "note": "load generator and server share the same cores; client cost is inside the latencies",
        },
    )
    return 0 if all(lv["errors"] == 0 for lv in (*levels, *hostile)) else 1


if __name__ == "__main__":
    sys.exit(main())
