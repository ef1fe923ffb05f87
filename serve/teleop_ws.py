"""``edge-serve --teleop``: the live drive page at ``/`` and its WebSocket ``/ws/drive``, one drive per tab.

The drive itself (env, policy, modes, e-stop, recording) is ``edgebc.simharness.teleop``; this module is
the transport: it checks the tab (origin, token, the cap on drives), runs the drive's control loop at the
control rate with every physics step on a worker thread (so ``/act`` on the event loop is never starved),
and relays the tab's messages (``teleop_protocol`` defines them).

The token travels in ``hello``, never in the URL (URLs end up in logs and browser history, and a browser's
WebSocket cannot set an Authorization header). Refusals at the handshake are one-line plain-text HTTP
answers: 403 for a foreign Origin (CORS does not cover WebSockets, so the check is here), 503 above the
cap on concurrent drives (``--max-drives``).
"""
from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from fastapi import FastAPI, WebSocket
from fastapi.responses import FileResponse, PlainTextResponse
from fastapi.staticfiles import StaticFiles
from starlette.websockets import WebSocketDisconnect

from edgebc.runtime.actions import action_id
from edgebc.runtime.cli import float_in, int_in
from edgebc.runtime.errors import EdgeBCError

from .teleop_protocol import BadMessage, Estop, Hello, Input, Mode, Ping, Record, Reset, parse_message

log = logging.getLogger("edgebc.serve.teleop")

STATIC = Path(__file__).parent / "static" / "teleop"
DEFAULT_MAX_DRIVES = 4
DEFAULT_IDLE_S = 300.0
HELLO_TIMEOUT_S = 10.0  # a slot reserved at the handshake is given back if no hello comes within this


# ------------------------------------------------------------------------------ CLI glue
def add_teleop_arguments(p) -> None:
    g = p.add_argument_group("teleoperation page (--teleop)")
    g.add_argument("--teleop", action="store_true",
                   help="serve the live drive page at / and its WebSocket /ws/drive (needs edgebc[sim])")
    g.add_argument("--max-drives", type=int_in(1, 64), default=DEFAULT_MAX_DRIVES,
                   help="concurrent drives (one per tab; 503 above it; per process with --workers)")
    g.add_argument("--drive-idle-s", type=float_in(0, None, lo_open=True), default=DEFAULT_IDLE_S,
                   help="end a drive after this many seconds without a message from its tab")
    g.add_argument("--control-hz", type=float_in(0, 60, lo_open=True), default=10.0, help="control rate of every drive")


def teleop_options(args) -> dict | None:
    """The --teleop flags as create_app's ``teleop`` argument (None without --teleop)."""
    if not args.teleop:
        return None
    return {"max_drives": args.max_drives, "idle_s": args.drive_idle_s, "control_hz": args.control_hz}


# ------------------------------------------------------------------------------- the app
@dataclass
class _Controls:
    """What the tab asked for last; the drive loop reads it once per control step."""

    mode: str = "human"
    human: int | None = None
    seq: int | None = None
    estop: bool = False
    record: bool = False
    reset: dict | None = None


def mount_teleop(app: FastAPI, bundle, *, token: str | None, cors_origins: Sequence[str] = (), recorder=None,
                 max_drives: int = DEFAULT_MAX_DRIVES, idle_s: float = DEFAULT_IDLE_S, control_hz: float = 10.0,
                 hello_timeout_s: float = HELLO_TIMEOUT_S, load_kwargs: dict | None = None) -> None:
    """Add ``/``, ``/teleop/*``, ``/teleop/status`` and ``/ws/drive`` to ``app``; ``recorder`` is the app's
    /demonstrations recorder (None: recording is off). Loads its own copy of the policy, with the app's
    ``load_kwargs`` (its trust settings): ``Policy.act`` reuses one buffer, and the drives must not share /act's."""
    try:
        from edgebc.simharness.teleop import DriveSession, DriveSpec, SimError
    except ImportError as e:
        raise EdgeBCError(f"--teleop needs the simulator ({e.name} is missing): pip install 'edgebc[sim]'") from None
    from edgebc.runtime import load

    policy = load(bundle, threads=1, **(load_kwargs or {}))
    policy_lock = threading.Lock()
    pool = ThreadPoolExecutor(max_workers=max_drives, thread_name_prefix="edgebc-drive")
    token_bytes = token.encode() if token else None
    allowed_origins = set(cors_origins)
    drives: set[str] = set()  # ids of the drives holding a slot (a slot is taken at the handshake)
    app.state.teleop = {"drives": drives, "max_drives": max_drives}

    @app.get("/", include_in_schema=False)
    async def page():
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    @app.get("/teleop/status", summary="Teleoperation: drives running and the cap")
    async def status():
        return {"drives": len(drives), "max_drives": max_drives, "control_hz": control_hz,
                "recording_available": recorder is not None, "token_required": token_bytes is not None}

    app.mount("/teleop", StaticFiles(directory=STATIC), name="teleop-static")

    def origin_ok(ws: WebSocket) -> bool:
        origin = ws.headers.get("origin")
        if origin is None or origin in allowed_origins:  # not a browser, or a frontend the operator allowed
            return True
        host = ws.headers.get("host", "")
        return origin in (f"http://{host}", f"https://{host}")

    async def deny(ws: WebSocket, status: int, line: str) -> None:
        await ws.send_denial_response(PlainTextResponse(line + "\n", status_code=status))

    def spec_from(msg, base=None):
        fields = {k: v for k, v in msg.model_dump().items() if k in ("town_seed", "town", "route_index",
                                                                      "start", "goal") and v is not None}
        if base is not None:
            keep = {k: getattr(base, k) for k in ("town_seed", "town", "route_index", "start", "goal")}
            if {"town_seed", "town", "route_index"} & fields.keys() or ("start" in fields) != ("goal" in fields):
                keep.update(start=None, goal=None)  # another route: the old endpoints do not apply
            if "town_seed" in fields and "town" not in fields:
                keep["town"] = None
            fields = keep | fields
        try:
            return DriveSpec(**fields)
        except SimError as e:
            raise BadMessage("bad_route", str(e), 422) from None

    @app.websocket("/ws/drive")
    async def drive(ws: WebSocket):
        if not origin_ok(ws):
            return await deny(ws, 403, f"edge-serve: origin {ws.headers.get('origin')} is not allowed "
                                       "(start edge-serve with --cors-origin ORIGIN)")
        if len(drives) >= max_drives:
            return await deny(ws, 503, f"edge-serve: {max_drives} drives are running (--max-drives); "
                                       "close a tab or try again later")
        drive_id = uuid.uuid4().hex[:8]
        drives.add(drive_id)
        loop = asyncio.get_running_loop()
        session = None
        try:
            await ws.accept()
            started = await _start(ws, drive_id, loop)
            if started is not None:
                session = started[0]
                await _run(ws, *started, loop)
        except WebSocketDisconnect:
            pass
        finally:
            drives.discard(drive_id)
            if session is not None:
                await loop.run_in_executor(pool, session.close)

    async def _start(ws: WebSocket, drive_id: str, loop):
        """Wait for hello, check it, build the drive: (session, controls), or None (after an error message and
        a close) if refused."""
        try:
            text = await asyncio.wait_for(ws.receive_text(), hello_timeout_s)
        except asyncio.TimeoutError:
            await _refuse(ws, BadMessage("hello_timeout", f"send hello within {hello_timeout_s:g} s"), 4408)
            return None
        except KeyError:  # a binary first message
            await _refuse(ws, BadMessage("bad_message", "the first message must be a JSON hello"), 4400)
            return None
        try:
            hello = parse_message(text)
            if not isinstance(hello, Hello):
                raise BadMessage("hello_first", "the first message must be {\"type\": \"hello\", ...}")
            if token_bytes is not None and not hmac.compare_digest((hello.token or "").encode(), token_bytes):
                raise BadMessage("unauthorized", "missing or wrong token (send it in hello: {\"token\": ...})", 401)
            spec = spec_from(hello)
        except BadMessage as e:
            await _refuse(ws, e, 4401 if e.status == 401 else 4400)
            return None
        try:
            session = await loop.run_in_executor(pool, lambda: DriveSession(
                policy, spec, session_id=f"teleop-{drive_id}", control_hz=control_hz, recorder=recorder,
                policy_lock=policy_lock))
        except SimError as e:
            await _refuse(ws, BadMessage("bad_route", str(e), 422), 4400)
            return None
        except Exception as e:  # a bug, not the tab's fault: say so in one line, keep the server up
            log.exception("could not start a drive for %s", hello.model_dump(exclude={"token"}))
            await _refuse(ws, BadMessage("internal_error", f"{type(e).__name__}: the drive failed to start; see "
                                         "the server log", 500), 1011)
            return None
        await ws.send_text(json.dumps(session.ready))
        return session, _Controls(mode=hello.mode)

    async def _refuse(ws: WebSocket, e: BadMessage, code: int) -> None:
        await ws.send_text(json.dumps(e.body()))
        await ws.close(code=code, reason=e.code)

    async def _run(ws: WebSocket, session, ctl: _Controls, loop) -> None:
        stop = asyncio.Event()
        send_lock = asyncio.Lock()
        last_heard = [time.monotonic()]

        async def send_json(obj: dict) -> None:
            async with send_lock:
                await ws.send_text(json.dumps(obj))

        async def receive() -> None:
            try:
                while True:
                    msg = await ws.receive()
                    if msg["type"] == "websocket.disconnect":
                        return
                    last_heard[0] = time.monotonic()
                    try:
                        if msg.get("text") is None:
                            raise BadMessage("binary_not_accepted", "send JSON text messages")
                        reply = _apply(parse_message(msg["text"]), ctl, session)
                        if reply is not None:
                            await send_json(reply)
                    except BadMessage as e:
                        await send_json(e.body())
            except (WebSocketDisconnect, RuntimeError):
                return
            finally:
                stop.set()

        def _apply(m, ctl: _Controls, session) -> dict | None:
            """Update the controls from one message; returns the reply to send, if any."""
            if isinstance(m, Input):
                try:
                    ctl.human = None if m.action is None else action_id(m.action)
                except ValueError as e:
                    raise BadMessage("unknown_action", f"{e}") from None
                ctl.seq = m.seq
            elif isinstance(m, Mode):
                ctl.mode = m.mode
            elif isinstance(m, Estop):
                ctl.estop = m.on
            elif isinstance(m, Record):
                if m.on and recorder is None:
                    raise BadMessage("recording_disabled",
                                     "recording is off: start edge-serve with --record-dir DIR", 404)
                ctl.record = m.on
            elif isinstance(m, Reset):
                ctl.reset = {"spec": spec_from(m, session.spec)}
            elif isinstance(m, Hello):
                raise BadMessage("already_started", "this tab's drive is running; send reset to change route")
            elif isinstance(m, Ping):
                return {"type": "pong", "t": m.t, "server_t": time.time()}
            return None

        receiver = asyncio.create_task(receive())
        period = 1.0 / control_hz
        next_t = time.monotonic()
        try:
            while not stop.is_set():
                if time.monotonic() - last_heard[0] > idle_s:
                    await send_json({"type": "ended", "reason": "idle",
                                     "message": f"no input for {idle_s:g} s; reload to drive again"})
                    await ws.close(code=1000, reason="idle timeout")
                    break
                if ctl.reset is not None:
                    spec, ctl.reset = ctl.reset["spec"], None
                    try:
                        ready = await loop.run_in_executor(pool, session.reset, spec)
                    except SimError as e:
                        await send_json(BadMessage("bad_route", str(e), 422).body())
                    else:
                        await send_json(ready)
                    next_t = time.monotonic()
                seq = ctl.seq
                state, frame = await loop.run_in_executor(pool, session.step, ctl.human, ctl.mode, ctl.estop,
                                                          ctl.record)
                state["ack"] = seq
                state["drive"] = session.session_id
                async with send_lock:
                    await ws.send_text(json.dumps(state))
                    await ws.send_bytes(frame)
                next_t += period
                delay = next_t - time.monotonic()
                if delay < -period:  # fell behind (a slow reset, a loaded host): keep the rate, drop the debt
                    next_t, delay = time.monotonic(), 0.0
                try:
                    await asyncio.wait_for(stop.wait(), max(0.0, delay))
                except asyncio.TimeoutError:
                    pass
        except (WebSocketDisconnect, RuntimeError):
            pass  # the tab went away mid-send
        except Exception as e:
            log.exception("drive %s failed", session.session_id)
            with contextlib.suppress(Exception):
                await send_json(BadMessage("internal_error", f"{type(e).__name__}: the drive failed; see the server "
                                           "log", 500).body())
                await ws.close(code=1011, reason="internal error")
        finally:
            receiver.cancel()
            try:
                await receiver
            except (asyncio.CancelledError, Exception):
                pass
