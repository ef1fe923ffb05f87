"""Run one measurement of a bundle in a fresh process (``measure``), and the frames it is measured on."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import EdgeBCError, ProfileError
from ..providers import ExecutionConfig

#: Frames handed to the subprocess (cycled): enough variety, and a buffer small next to the model (~1 MB at 64x64).
MAX_UNIQUE_FRAMES = 256
SAMPLE_FRAMES = "sample_frames.npz"


def measure(
    bundle: str | os.PathLike,
    images: np.ndarray,
    *,
    threads: int | None = None,
    frames: int = 1000,
    min_seconds: float = 2.0,
    warmup: int = 50,
    max_frames: int = 50_000,
    cpus: Sequence[int] | None = None,
    timeout: float = 900.0,
    providers=None,
    on: str | None = None,
    remote_python: str = "python3",
    trusted_keys: Sequence[str | os.PathLike] | None = None,
    allow_native: bool = False,
) -> dict:
    """Run one measurement in a fresh subprocess and return its raw result.

    ``images``: N x H x W uint8 path images (cycled; at most MAX_UNIQUE_FRAMES are sent).
    Returns pid, import/load/first-inference ms, frames, seconds, CPU use, memory (kB, VmRSS/VmHWM at
    start, after import, after load, end) and per-stage samples in ns. Errors in the subprocess are
    re-raised here as the same edgebc error type. ``providers``: as for ``load`` (a string, list or
    ExecutionConfig); the result's ``execution`` says what ran. ``on``: a command prefix (``ssh pi@scooter``)
    that runs the measurement on another machine instead (see ``_measure_remote``).
    """
    images = np.ascontiguousarray(np.asarray(images)[:MAX_UNIQUE_FRAMES])
    if images.dtype != np.uint8 or images.ndim != 3 or len(images) == 0:
        raise ProfileError(f"frames must be a non-empty N x H x W uint8 array, got {images.shape} {images.dtype}")
    if not np.any(images):
        raise ProfileError("all frames are zero: profile on real path images (--images DATASET)")
    spec = {
        "threads": threads,
        "frames_min": int(frames),
        "min_seconds": float(min_seconds),
        "warmup": int(warmup),
        "max_frames": int(max(max_frames, 1)),
        "cpus": list(cpus) if cpus else None,
        "execution": ExecutionConfig.of(providers).to_dict() if providers is not None else None,
        # None: the measuring process reads $EDGEBC_TRUSTED_KEYS from the environment it inherits.
        "trusted_keys": None if trusted_keys is None else [str(Path(k).resolve()) for k in trusted_keys],
        "allow_native": bool(allow_native),
    }
    if on:
        result = _measure_remote(bundle, images, spec, on=on, python=remote_python, timeout=timeout)
    else:
        result = _measure_here(bundle, images, spec, threads=threads, timeout=timeout)
    if "error" in result:
        err = result["error"]
        from .. import errors

        cls = getattr(errors, err["type"], ProfileError)
        raise (cls if isinstance(cls, type) and issubclass(cls, EdgeBCError) else ProfileError)(err["message"])
    return result


def _measure_here(bundle, images: np.ndarray, spec: dict, *, threads, timeout: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="edge-profile-") as tmp:
        tmp = Path(tmp)
        np.save(tmp / "frames.npy", images)
        spec = spec | {
            "bundle": str(Path(bundle).resolve()),
            "frames": str(tmp / "frames.npy"),
            "result": str(tmp / "result.json"),
        }
        (tmp / "spec.json").write_text(json.dumps(spec))
        env = dict(os.environ)
        if threads:
            env["OMP_NUM_THREADS"] = str(threads)  # nothing else in the process may spawn more threads than the cap
        cmd = [sys.executable, "-m", "edgebc.runtime.profiler.worker", str(tmp / "spec.json")]
        try:
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            raise ProfileError(
                f"measuring {bundle} took longer than {timeout:g} s; use fewer --frames or --min-seconds"
            ) from None
        rpath = tmp / "result.json"
        if not rpath.exists():
            tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            raise ProfileError(f"the measuring process for {bundle} died (exit {proc.returncode}): {tail}")
        return json.loads(rpath.read_text())


#: Run by the remote shell, with the tar stream (bundle/, frames.npy, spec.json) on its stdin: unpack into
#: a fresh folder, measure with the runtime installed there, print result.json, leave nothing behind.
REMOTE_SCRIPT = (
    'd=$(mktemp -d) && cd "$d" && tar xf - && {threads}"$PY" -m edgebc.runtime.profiler.worker spec.json '
    ">/dev/null 2>worker.err; if [ -f result.json ]; then cat result.json; else tail -n 3 worker.err >&2; fi; "
    'cd / && rm -rf "$d"'
)


def _measure_remote(bundle, images: np.ndarray, spec: dict, *, on: str, python: str, timeout: float) -> dict:
    """Measure on the machine behind the command prefix ``on``: the bundle and frames go there as a tar
    stream on stdin, ``python -m edgebc.runtime.profiler.worker`` runs with that machine's runtime-only
    install, and result.json comes back on stdout. Any prefix that runs a shell command works
    (``ssh pi@scooter``, ``docker exec -i box``, ``env -i PATH=... bash -c``)."""
    import io
    import shlex
    import tarfile

    buf = io.BytesIO()
    keys = spec.get("trusted_keys") or []
    # The trusted public keys travel with the bundle: the device has no access to this host's files.
    remote = spec | {"bundle": "bundle", "frames": "frames.npy", "result": "result.json"}
    if keys:
        remote["trusted_keys"] = [f"keys/{i}.pub" for i in range(len(keys))]
    with tarfile.open(fileobj=buf, mode="w") as tar:
        tar.add(Path(bundle).resolve(), arcname="bundle")
        for i, k in enumerate(keys):
            tar.add(k, arcname=f"keys/{i}.pub")
        for name, data in (("frames.npy", _npy_bytes(images)), ("spec.json", json.dumps(remote).encode())):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    threads = f"OMP_NUM_THREADS={int(spec['threads'])} " if spec.get("threads") else ""
    script = f"PY={shlex.quote(python)}; " + REMOTE_SCRIPT.format(threads=threads)
    cmd = [*shlex.split(on), script]
    try:
        proc = subprocess.run(cmd, input=buf.getvalue(), capture_output=True, timeout=timeout)
    except FileNotFoundError:
        raise ProfileError(f"--on {on!r}: cannot run {shlex.split(on)[0]!r}") from None
    except subprocess.TimeoutExpired:
        raise ProfileError(f"measuring {bundle} through {on!r} took longer than {timeout:g} s") from None
    try:
        return json.loads(proc.stdout)
    except ValueError:
        tail = (proc.stderr.decode(errors="replace").strip().splitlines() or ["no output"])[-1]
        raise ProfileError(
            f"--on {on!r}: no result came back (exit {proc.returncode}): {tail}; the device needs "
            f"'pip install edgebc' and {python} on its PATH"
        ) from None


def _npy_bytes(a: np.ndarray) -> bytes:
    import io

    b = io.BytesIO()
    np.save(b, a)
    return b.getvalue()


# ---- inputs --------------------------------------------------------------------------------


def sample_frames() -> tuple[np.ndarray, str]:
    """The path images shipped with edgebc (``edgebc.profiles/sample_frames.npz``) and where they came from."""
    from importlib import resources

    res = resources.files("edgebc.profiles") / SAMPLE_FRAMES
    if not res.is_file():
        raise ProfileError(f"edgebc.profiles/{SAMPLE_FRAMES} is missing from this install; pass --images DATASET")
    with res.open("rb") as f, np.load(f) as z:
        return np.asarray(z["images"]), str(z["source"]) if "source" in z else "packaged sample"


def load_frames(images: str | os.PathLike | None) -> tuple[np.ndarray, str]:
    """Frames from a dataset folder / labels CSV, else the packaged sample."""
    if images is None:
        frames, source = sample_frames()
        return frames, f"packaged sample ({source})"
    from ..dataset import load_dataset

    ds = load_dataset(images)
    return ds.images, f"dataset {images}"
