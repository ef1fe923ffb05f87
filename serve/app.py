"""edge-serve: the HTTP service a teleoperation frontend talks to (FastAPI app + uvicorn CLI).

``POST /act`` answers the policy's action for a path image; ``POST /demonstrations`` records
what the human did as behavior-cloning data; ``/healthz``, ``/model``, ``/metrics``, ``/docs``.
The policy is loaded through ``edgebc.runtime.load`` (no torch). Every refusal is a JSON error
``{error, message, status, request_id}`` with a precise status, and the server keeps serving.

    curl -s --data-binary @frame.png -H 'Content-Type: image/png' localhost:8000/act
    curl -s --data-binary @frame.raw -H 'Content-Type: application/octet-stream' -H 'X-Image-Shape: 64x64' \\
        localhost:8000/act
    curl -s -H 'Content-Type: application/json' -d '{"image_b64": "..."}' localhost:8000/act
    curl -s --data-binary @frame.png -H 'Content-Type: image/png' \\
        'localhost:8000/demonstrations?action=left&session_id=op1'
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import os
import re
import sys
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Sequence

from fastapi import Depends, FastAPI, Header, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, Field, TypeAdapter, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from edgebc.runtime.actions import ACTIONS, action_id
from edgebc.runtime.cli import ArgumentParser, run_cli
from edgebc.runtime.errors import EdgeBCError
from edgebc.runtime.providers import add_provider_arguments, config_from_args

from .decode import BODY_TYPES, JSON_TYPE, RAW_TYPE, ImageDecoder, RequestError, media_type
from .metrics import Metrics
from .recorder import ID_PATTERN, DemoRecorder

log = logging.getLogger("edgebc.serve")

DEFAULT_MAX_BODY = 2_000_000
DEFAULT_MAX_PIXELS = 2048 * 2048
INLINE_MAX_MS = 2.0  # policies quicker than this decide on the event loop (see create_app) ...
INLINE_MAX_BODY = 64_000
TOKEN_ENV = "EDGEBC_API_TOKEN"
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")


# ---------------------------------------------------------------------------- schemas
class Probs(BaseModel):
    forward: float
    left: float
    right: float
    stop: float


class ActResponse(BaseModel):
    action: str = Field(description=f"one of {', '.join(ACTIONS)}")
    action_id: int = Field(ge=0, le=len(ACTIONS) - 1)
    probs: Probs
    latency_ms: float = Field(description="time spent in Policy.act (decode and HTTP excluded)")
    model: str
    request_id: str


class ActJSON(BaseModel):
    """An image in a JSON body: base64 of a PNG/JPEG file, or of raw uint8 pixels when ``shape`` is given."""

    image_b64: str
    shape: str | None = Field(None, description="HxW or HxWxC for raw pixels, e.g. 64x64", examples=["64x64"])
    resize: bool = False


class DemoJSON(ActJSON):
    action: str = Field(description=f"the human's action: {', '.join(ACTIONS)} (or fwd, or 0-3)")
    session_id: str | None = Field(None, pattern=ID_PATTERN)
    episode_id: str | None = Field(None, pattern=ID_PATTERN)
    step: int | None = Field(None, ge=0, le=10**9)


class DemoResponse(BaseModel):
    file: str = Field(description="the image's path inside the record dir (chosen by the server)")
    action: str
    action_id: int
    episode: str
    frames: int = Field(description="rows in labels.csv after this one")
    request_id: str


class ErrorBody(BaseModel):
    error: str = Field(description="stable machine-readable code, e.g. wrong_size")
    message: str
    status: int
    request_id: str | None = None
    expected_shape: list[int] | None = None
    expected: list[str] | None = None
    errors: list[Any] | None = None


_ERRORS = {s: {"model": ErrorBody} for s in (400, 401, 404, 413, 415, 422)}


def _body_doc(model: type[BaseModel]) -> dict:
    binary = {"schema": {"type": "string", "format": "binary"}}
    return {
        "requestBody": {
            "required": True,
            "content": {
                "image/png": binary,
                "image/jpeg": binary,
                RAW_TYPE: binary,
                JSON_TYPE: {"schema": model.model_json_schema(ref_template="#/components/schemas/{model}")},
            },
        }
    }


# ------------------------------------------------------------------------- middleware
class RequestMetrics:
    """Pure ASGI middleware: a request id on every response, counts and latency per route into Metrics."""

    def __init__(self, app, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        rid = None
        for k, v in scope["headers"]:
            if k == b"x-request-id":
                rid = v.decode("latin-1")
                break
        if rid is None or not _REQUEST_ID.match(rid):
            rid = uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        status = 500

        async def send_wrapper(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = [*message.get("headers", []), (b"x-request-id", rid.encode())]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.observe(scope["method"], route, status, time.perf_counter() - t0)


# --------------------------------------------------------------------------------- app
async def read_body(request: Request, limit: int) -> bytes:
    """The body, refused with 413 as soon as it passes ``limit`` bytes (checked while streaming, not after).

    Not FastAPI's ``max_body_size``: its 413 is plain text, and every refusal here is a JSON error.
    """
    declared = request.headers.get("content-length")
    if declared is not None:
        if not declared.isdigit():
            raise RequestError(400, "bad_content_length", f"Content-Length {declared!r} is not a number")
        if int(declared) > limit:
            raise RequestError(413, "body_too_large", f"body is {declared} bytes, the limit is {limit}")
    chunks, size = [], 0
    try:
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise RequestError(413, "body_too_large", f"body is over the limit of {limit} bytes")
            chunks.append(chunk)
    except ClientDisconnect:
        raise RequestError(400, "truncated_body", "client disconnected before the whole body arrived") from None
    return b"".join(chunks)


_ACT_PARAMS = [
    {
        "name": "resize",
        "in": "query",
        "required": False,
        "description": "resize an image of another size instead of refusing it",
        "schema": {"type": "boolean", "default": False},
    },
    {
        "name": "shape",
        "in": "query",
        "required": False,
        "description": "raw bodies: HxW or HxWxC",
        "schema": {"type": "string", "examples": ["64x64"]},
    },
    {
        "name": "x-image-shape",
        "in": "header",
        "required": False,
        "description": "raw bodies: HxW or HxWxC",
        "schema": {"type": "string"},
    },
]
_BOOL = TypeAdapter(bool)  # pydantic's parsing, as FastAPI's Query(bool) does it


def query_flag(request: Request, name: str) -> bool:
    """A boolean query parameter, False when absent; 422 (as FastAPI's own validation) when not a boolean."""
    value = request.query_params.get(name)
    if value is None:
        return False
    try:
        return _BOOL.validate_python(value)
    except ValidationError as e:
        errs = [{"type": err["type"], "loc": ["query", name], "msg": err["msg"]} for err in e.errors(include_url=False)]
        raise RequestError(422, "invalid_request", "request parameters are invalid", errors=errs) from None


def _content_type(request: Request) -> str:
    mtype = media_type(request.headers.get("content-type"))
    if mtype not in BODY_TYPES:
        raise RequestError(
            415,
            "unsupported_media_type",
            f"content type {mtype or '(none)'!r} is not accepted; send one of {', '.join(BODY_TYPES)}",
        )
    return mtype


def _parse_json(model: type[BaseModel], body: bytes) -> BaseModel:
    if not body:
        raise RequestError(400, "empty_body", "request body is empty; send a JSON object")
    try:
        return model.model_validate_json(body)
    except ValidationError as e:
        errs = e.errors(include_url=False, include_context=False, include_input=False)
        if any(err["type"] == "json_invalid" for err in errs):
            raise RequestError(400, "bad_json", "body is not valid JSON") from None
        raise RequestError(422, "invalid_request", "JSON body does not match the schema", errors=errs) from None


def create_app(
    bundle: str | os.PathLike,
    *,
    token: str | None = None,
    record_dir: str | os.PathLike | None = None,
    threads: int | None = None,
    max_body_bytes: int = DEFAULT_MAX_BODY,
    cors_origins: Sequence[str] = (),
    max_image_pixels: int = DEFAULT_MAX_PIXELS,
    execution: dict | None = None,
) -> FastAPI:
    """The FastAPI app serving ``bundle``; loads it now, so a bad bundle fails here (BundleError), not on a request.

    ``threads`` is onnxruntime's intra-op thread count, default 1: concurrency comes from requests,
    and one 64x64 frame gains nothing from more threads on a 2-core board (they would spin on the
    core the event loop needs). An /act request is decoded and decided on the event loop itself when
    the policy is quick (warm ``act`` under ``INLINE_MAX_MS``, as edgecnn's ~0.1 ms is) and the body
    frame-sized (``INLINE_MAX_BODY``): a hop to a thread costs more than such a request and, through
    the GIL's 5 ms switch interval, lengthens the latency tail. Otherwise it goes to one dedicated
    thread, so a slow model or a big image to resize does not stall /healthz. ``Policy.act`` reuses
    one input buffer, so a lock keeps two calls from overlapping. /demonstrations decode and write
    on a small pool of their own, so disk fsyncs never delay an /act answer.
    """
    from edgebc.runtime import load

    if max_body_bytes < 1:
        raise ValueError(f"max_body_bytes must be >= 1, got {max_body_bytes}")
    from edgebc.runtime.providers import ExecutionConfig

    # ``execution``: an ExecutionConfig as a dict (it travels to --workers processes as JSON); None runs on CPU.
    policy = load(bundle, threads=threads or 1, providers=ExecutionConfig(**execution) if execution else None)
    recorder = (
        DemoRecorder(record_dir, meta={"image_spec": policy.manifest["image_spec"], "bundle": policy.name})
        if record_dir is not None
        else None
    )
    decoder = ImageDecoder(policy.spec.shape, max_image_pixels)
    infer_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="edgebc-infer")
    inline = policy.median_act_ms(frames=5) < INLINE_MAX_MS  # a few ms at start-up
    io_pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="edgebc-io")
    metrics = Metrics(
        {
            "name": policy.name,
            "kind": policy.kind,
            "precision": policy.precision,
            "providers": ",".join(policy.providers),
        }
    )
    token_bytes = token.encode() if token else None

    @contextlib.asynccontextmanager
    async def lifespan(_app: FastAPI):
        yield
        infer_pool.shutdown(wait=True)
        io_pool.shutdown(wait=True)

    app = FastAPI(
        title="edgebc serve", version="1", description=__doc__, lifespan=lifespan, responses={404: {"model": ErrorBody}}
    )
    app.state.policy, app.state.recorder, app.state.metrics = policy, recorder, metrics

    bearer = HTTPBearer(auto_error=False, description="the server's --token / EDGEBC_API_TOKEN")

    def require_token(request: Request, cred: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:
        # compare_digest: the time taken must not tell an attacker how much of a guess was right.
        if cred is None or not hmac.compare_digest(cred.credentials.encode(), token_bytes):
            raise RequestError(401, "unauthorized", "missing or wrong bearer token (Authorization: Bearer <token>)")

    guarded = [Depends(require_token)] if token_bytes else []

    def decode(body: bytes, mtype: str, shape: str | None, resize: bool, model: type[BaseModel]):
        """Body -> (image, parsed JSON or None), in a worker thread."""
        if mtype == JSON_TYPE:
            req = _parse_json(model, body)
            return decoder.base64(req.image_b64, req.shape, resize=req.resize or resize), req
        if mtype == RAW_TYPE:
            return decoder.raw(body, shape, resize=resize), None
        return decoder.encoded(body, mtype, resize=resize), None

    act_lock = threading.Lock()  # inline and thread-pool requests can overlap; act() must not

    def decide(body: bytes, mtype: str, shape: str | None, resize: bool):
        image, _ = decode(body, mtype, shape, resize, ActJSON)
        with act_lock:
            return policy.act(image)

    # -- errors: one JSON shape for every refusal ---------------------------------------
    def error_response(request: Request, status: int, code: str, message: str, **extra) -> JSONResponse:
        metrics.error(getattr(request.scope.get("route"), "path", "unmatched"), code)
        body = {
            "error": code,
            "message": message,
            "status": status,
            "request_id": request.scope.get("state", {}).get("request_id"),
            **extra,
        }
        headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
        return JSONResponse(body, status_code=status, headers=headers)

    @app.exception_handler(RequestError)
    async def _request_error(request: Request, e: RequestError):
        return error_response(request, e.status, e.code, e.message, **e.extra)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, e: RequestValidationError):
        errs = [{k: v for k, v in err.items() if k in ("type", "loc", "msg")} for err in e.errors()]
        return error_response(request, 422, "invalid_request", "request parameters are invalid", errors=errs)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, e: StarletteHTTPException):
        code = {404: "not_found", 405: "method_not_allowed"}.get(e.status_code, "http_error")
        return error_response(request, e.status_code, code, str(e.detail))

    @app.exception_handler(Exception)
    async def _internal_error(request: Request, e: Exception):
        log.exception("unhandled error on %s", request.url.path)
        return error_response(request, 500, "internal_error", f"{type(e).__name__}: the server failed; see its log")

    # -- routes -------------------------------------------------------------------------
    @app.post(
        "/act",
        response_model=ActResponse,
        dependencies=guarded,
        responses=_ERRORS,
        openapi_extra={**_body_doc(ActJSON), "parameters": _ACT_PARAMS},
        summary="The policy's action for one path image",
    )
    async def act(request: Request):
        # The parameters in _ACT_PARAMS are read here rather than declared as Query()/Header() arguments:
        # FastAPI's per-request parameter solving was ~0.09 ms of the ~0.45 ms an /act took (bench_serve).
        resize = query_flag(request, "resize")
        shape = request.headers.get("x-image-shape") or request.query_params.get("shape")
        mtype = _content_type(request)
        body = await read_body(request, max_body_bytes)
        args = (body, mtype, shape, resize)
        if inline and len(body) <= INLINE_MAX_BODY:
            d = decide(*args)
        else:
            d = await asyncio.get_running_loop().run_in_executor(infer_pool, decide, *args)
        metrics.observe_inference(d.latency_ms / 1e3)
        return {**d.to_dict(), "model": policy.name, "request_id": request.state.request_id}

    @app.post(
        "/demonstrations",
        response_model=DemoResponse,
        status_code=201,
        dependencies=guarded,
        responses=_ERRORS,
        openapi_extra=_body_doc(DemoJSON),
        summary="Record the human's action for one path image",
    )
    async def demonstrations(
        request: Request,
        action: str | None = Query(None, description="image bodies: the human's action"),
        session_id: str | None = Query(None, pattern=ID_PATTERN),
        episode_id: str | None = Query(None, pattern=ID_PATTERN),
        step: int | None = Query(None, ge=0, le=10**9),
        resize: bool = Query(False),
        shape: str | None = Query(None, description="raw bodies: HxW or HxWxC"),
        x_image_shape: str | None = Header(None),
    ):
        if recorder is None:
            raise RequestError(404, "recording_disabled", "recording is off: start edge-serve with --record-dir DIR")
        mtype = _content_type(request)
        body = await read_body(request, max_body_bytes)

        def record():
            image, req = decode(body, mtype, x_image_shape or shape, resize, DemoJSON)
            fields = (
                req.model_dump()
                if req is not None
                else {"action": action, "session_id": session_id, "episode_id": episode_id, "step": step}
            )
            if fields["action"] is None:
                raise RequestError(422, "missing_action", "the human's action is required (?action=left, or in JSON)")
            try:
                aid = action_id(fields["action"])
            except ValueError as e:
                raise RequestError(422, "unknown_action", str(e), expected=list(ACTIONS)) from None
            name = recorder.add(
                image, aid, session_id=fields["session_id"], episode_id=fields["episode_id"], step=fields["step"]
            )
            episode = "-".join(p for p in (fields["session_id"], fields["episode_id"]) if p) or "teleop"
            return {
                "file": name,
                "action": ACTIONS[aid],
                "action_id": aid,
                "episode": episode,
                "frames": recorder.frames,
                "request_id": request.state.request_id,
            }

        return await asyncio.get_running_loop().run_in_executor(io_pool, record)

    @app.get("/healthz", summary="Liveness: the model is loaded and the server answers")
    async def healthz():
        return {"status": "ok", "model": policy.name, "uptime_s": round(time.time() - metrics.started, 3)}

    @app.get("/model", summary="The bundle manifest the server loaded, and the execution providers it runs on")
    async def model():
        return policy.manifest | {"execution": {"providers": policy.providers}}

    @app.get("/metrics", response_class=PlainTextResponse, summary="Prometheus text-format metrics")
    async def prom():
        return PlainTextResponse(metrics.render(), media_type="text/plain; version=0.0.4; charset=utf-8")

    if cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(cors_origins),
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type", "X-Image-Shape", "X-Request-ID"],
            expose_headers=["X-Request-ID"],
        )
    app.add_middleware(RequestMetrics, metrics=metrics)

    return app


# --------------------------------------------------------------------------------- CLI
def build_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="edge-serve", description="Serve a bundle over HTTP: /act, /demonstrations, /metrics, /docs."
    )
    p.add_argument("bundle", type=Path, help="bundle folder written by edge-export")
    p.add_argument("--host", default="127.0.0.1", help="address to bind; loopback unless you mean to expose it")
    p.add_argument("--port", type=int, default=8000, help="TCP port to listen on")
    p.add_argument(
        "--token",
        default=None,
        help=f"require 'Authorization: Bearer TOKEN' on /act and /demonstrations; falls back to ${TOKEN_ENV} "
        "(prefer the variable: a flag shows in ps)",
    )
    p.add_argument(
        "--record-dir", type=Path, default=None, help="enable /demonstrations, appending to this dataset folder"
    )
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="server processes sharing the port (one per core to use them all; /metrics then counts "
        "the requests of the worker that answers it)",
    )
    p.add_argument(
        "--max-body-bytes", type=int, default=DEFAULT_MAX_BODY, help="largest request body accepted (413 above)"
    )
    p.add_argument(
        "--max-image-pixels",
        type=int,
        default=DEFAULT_MAX_PIXELS,
        help="largest image (height*width) decoded at all, e.g. for ?resize=true (413 above)",
    )
    p.add_argument(
        "--cors-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="allow browser frontends from this origin (repeatable), e.g. http://localhost:3000",
    )
    p.add_argument(
        "--log-level", default="warning", choices=["debug", "info", "warning", "error"], help="uvicorn log level"
    )
    p.add_argument("--access-log", action="store_true", help="log every request (costs throughput)")
    add_provider_arguments(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    import uvicorn

    args = build_parser().parse_args(argv)
    if not 0 <= args.port <= 65535:
        raise EdgeBCError(f"--port {args.port} is not a TCP port (0-65535)")
    if min(args.threads, args.workers, args.max_body_bytes, args.max_image_pixels) < 1:
        raise EdgeBCError("--threads, --workers, --max-body-bytes and --max-image-pixels must be >= 1")
    token = args.token or os.environ.get(TOKEN_ENV) or None
    config = {
        "bundle": str(args.bundle),
        "token": token,
        "threads": args.threads,
        "record_dir": str(args.record_dir) if args.record_dir else None,
        "max_body_bytes": args.max_body_bytes,
        "cors_origins": list(args.cors_origin),
        "max_image_pixels": args.max_image_pixels,
        "execution": cfg.to_dict() if (cfg := config_from_args(args)) else None,
    }
    app = create_app(**config)  # a bad bundle fails here, before binding
    if args.host not in ("127.0.0.1", "localhost", "::1") and token is None:
        print(
            f"edge-serve: warning: binding {args.host} without a token; anyone who can reach it can drive",
            file=sys.stderr,
        )
    print(
        f"edge-serve: {app.state.policy!r} on {', '.join(app.state.policy.providers)}, "
        f"http://{args.host}:{args.port} (docs at /docs)",
        file=sys.stderr,
        flush=True,
    )
    options = dict(
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        access_log=args.access_log,
        server_header=False,
        timeout_graceful_shutdown=5,
    )
    if args.workers == 1:
        uvicorn.run(app, **options)
    else:
        # uvicorn starts each worker process from an import string; the config travels in the environment
        # (the recorder is safe for several writers, see recorder.py).
        os.environ[_CONFIG_ENV] = json.dumps(config)
        uvicorn.run("edgebc.serve.app:app_from_env", factory=True, workers=args.workers, **options)
    return 0


_CONFIG_ENV = "EDGEBC_SERVE_CONFIG"


def app_from_env() -> FastAPI:
    """The app of one ``--workers`` process, built from the parent's validated configuration."""
    return create_app(**json.loads(os.environ[_CONFIG_ENV]))


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("edge-serve", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
