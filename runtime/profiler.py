"""edge-profile: does a bundle fit a device? Latency, memory and size measured against a device profile.

Measures the way onnxruntime_perf_test / trtexec / MLPerf single-stream do: load time, first
inference, warm-up, then N timed single frames or a minimum duration (whichever is longer), with
per-stage timing around ``Policy.preprocess`` / ``backend.predict_proba`` / argmax. All of that runs
in a fresh subprocess that imports only the runtime, so its peak RSS (VmHWM) is the policy
process's, not the profiler's. The profile caps the threads (and pins the cores where the host has
more); latency on another device is only ever an *estimate*, labelled as one.

Python API: ``measure(bundle, images, threads=...)`` (the raw subprocess run, used by the benchmarks)
and ``profile_bundle(bundle, profile, ...)`` (measure + budgets + verdicts -> report dict).
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from .atomic import atomic_write_json, atomic_write_text, staged_dir
from .cli import ArgumentParser, float_in, int_in, run_cli
from .device import DeviceProfile, load_profile, profile_names
from .errors import BundleError, EdgeBCError, ProfileError
from .manifest import read_manifest
from .outputs import OutputKind, check_output_dir

REPORT_FORMAT = "edgebc.profile"
REPORT_VERSION = 1
PERCENTILES = (50.0, 90.0, 95.0, 99.0, 99.9)
STAGES = ("preprocess", "inference", "postprocess")
#: Above this coefficient of variation the latency figures are flagged as too noisy to trust.
NOISY_COV = 0.25
#: A run shorter than this (timed part) is flagged as too short.
SHORT_SECONDS = 1.0
#: Frames handed to the subprocess (cycled): enough variety, and a buffer small next to the model (~1 MB at 64x64).
MAX_UNIQUE_FRAMES = 256
SAMPLE_FRAMES = "sample_frames.npz"


# ---- statistics ------------------------------------------------------------------------------

def _pkey(p: float) -> str:
    return "p" + (f"{p:g}".replace(".", "_") if p != int(p) else str(int(p)))


def latency_stats(samples_ms: Sequence[float]) -> dict:
    """mean, std, CoV, min/max, p50/p90/p95/p99/p99.9 (numpy 'linear' percentiles) and FPS of one stream."""
    x = np.asarray(samples_ms, dtype=np.float64)
    if x.size == 0:
        raise ValueError("no samples")
    mean = float(x.mean())
    std = float(x.std(ddof=1)) if x.size > 1 else 0.0
    out = {"n": int(x.size), "mean": mean, "std": std, "cov": std / mean if mean > 0 else 0.0,
           "min": float(x.min()), "max": float(x.max())}
    for p in PERCENTILES:
        out[_pkey(p)] = float(np.percentile(x, p))
    out["fps"] = 1000.0 / mean if mean > 0 else float("inf")
    return out


# ---- the measuring subprocess ----------------------------------------------------------------

def _proc_status_kb() -> dict[str, int]:
    """VmRSS/VmHWM of this process in kB (Linux /proc); elsewhere psutil's RSS and getrusage's max RSS."""
    out: dict[str, int] = {}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                k, _, v = line.partition(":")
                if k in ("VmRSS", "VmHWM"):
                    out[k] = int(v.split()[0])
    except OSError:
        import resource

        import psutil

        out["VmRSS"] = psutil.Process().memory_info().rss // 1024
        ru = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        out["VmHWM"] = ru // 1024 if sys.platform == "darwin" else ru  # bytes on macOS, kB on Linux
    return out


def _worker(spec_path: str) -> int:
    """Entry of the fresh measuring process: import the runtime, load, warm up, time frames, report."""
    spec = json.loads(Path(spec_path).read_text())
    result: dict = {"pid": os.getpid()}
    try:
        if spec.get("cpus"):
            os.sched_setaffinity(0, spec["cpus"])
        result["cpus"] = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
        mem = {"start": _proc_status_kb()}
        t = time.perf_counter()
        import onnxruntime

        from .actions import ACTIONS
        from .policy import Decision, load

        result["import_ms"] = (time.perf_counter() - t) * 1e3
        result["onnxruntime"] = onnxruntime.__version__
        mem["after_import"] = _proc_status_kb()
        images = np.load(spec["frames"])
        t = time.perf_counter()
        policy = load(spec["bundle"], threads=spec["threads"])
        result["load_ms"] = (time.perf_counter() - t) * 1e3
        mem["after_load"] = _proc_status_kb()
        resize = images.shape[1:3] != policy.spec.shape
        t = time.perf_counter()
        policy.act(images[0], resize=resize)
        result["first_inference_ms"] = (time.perf_counter() - t) * 1e3
        for k in range(spec["warmup"]):
            policy.act(images[k % len(images)], resize=resize)

        n_min, min_s, n_max = spec["frames_min"], spec["min_seconds"], spec["max_frames"]
        pre, inf, post = [], [], []
        clock = time.perf_counter_ns
        backend = policy.backend
        cpu0, t_start = os.times(), clock()
        deadline = t_start + int(min_s * 1e9)
        n = 0
        while n < n_max and (n < n_min or clock() < deadline):
            img = images[n % len(images)]
            # Exactly what Policy.act does, with a clock between the stages.
            t0 = clock()
            x = policy.preprocess(img, resize=resize)
            t1 = clock()
            probs = backend.predict_proba(x)[0]
            t2 = clock()
            i = int(np.argmax(probs))
            Decision(ACTIONS[i], i, probs, (t2 - t0) / 1e6)
            t3 = clock()
            pre.append(t1 - t0)
            inf.append(t2 - t1)
            post.append(t3 - t2)
            n += 1
        wall_ns = clock() - t_start
        cpu1 = os.times()
        mem["end"] = _proc_status_kb()
        cpu_s = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)
        result |= {
            "frames": n,
            "seconds": wall_ns / 1e9,
            "stopped_by": "max_frames"
            if n >= n_max and (n < n_min or wall_ns < min_s * 1e9)
            else ("min_seconds" if n > n_min else "frames"),
            "resized_input": bool(resize),
            # The policy process must stay torch-free and must not drag in the training or simulator stages.
            "heavy_modules_loaded": sorted(
                m for m in ("torch", "edgebc.bc", "edgebc.simharness", "matplotlib") if m in sys.modules
            ),
            "cpu": {"process_cpu_s": cpu_s, "wall_s": wall_ns / 1e9, "utilisation": cpu_s / (wall_ns / 1e9)},
            "memory_kb": mem,
            "samples_ns": {"preprocess": pre, "inference": inf, "postprocess": post},
        }
        rc = 0
    except EdgeBCError as e:
        result["error"] = {"type": type(e).__name__, "message": str(e)}
        rc = 2
    except (OSError, ValueError) as e:  # an unreadable frames file, a bad thread count
        result["error"] = {"type": "ProfileError", "message": f"{type(e).__name__}: {e}"}
        rc = 2
    Path(spec["result"]).write_text(json.dumps(result))
    return rc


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
) -> dict:
    """Run one measurement in a fresh subprocess and return its raw result.

    ``images``: N x H x W uint8 path images (cycled; at most MAX_UNIQUE_FRAMES are sent).
    Returns pid, import/load/first-inference ms, frames, seconds, CPU use, memory (kB, VmRSS/VmHWM at
    start, after import, after load, end) and per-stage samples in ns. Errors in the subprocess are
    re-raised here as the same edgebc error type.
    """
    images = np.ascontiguousarray(np.asarray(images)[:MAX_UNIQUE_FRAMES])
    if images.dtype != np.uint8 or images.ndim != 3 or len(images) == 0:
        raise ProfileError(f"frames must be a non-empty N x H x W uint8 array, got {images.shape} {images.dtype}")
    if not np.any(images):
        raise ProfileError("all frames are zero: profile on real path images (--images DATASET)")
    with tempfile.TemporaryDirectory(prefix="edge-profile-") as tmp:
        tmp = Path(tmp)
        np.save(tmp / "frames.npy", images)
        spec = {
            "bundle": str(Path(bundle).resolve()),
            "frames": str(tmp / "frames.npy"),
            "result": str(tmp / "result.json"),
            "threads": threads,
            "frames_min": int(frames),
            "min_seconds": float(min_seconds),
            "warmup": int(warmup),
            "max_frames": int(max(max_frames, 1)),
            "cpus": list(cpus) if cpus else None,
        }
        (tmp / "spec.json").write_text(json.dumps(spec))
        env = dict(os.environ)
        if threads:
            env["OMP_NUM_THREADS"] = str(threads)  # nothing else in the process may spawn more threads than the cap
        cmd = [
            sys.executable,
            "-c",
            "import sys; from edgebc.runtime.profiler import _worker; sys.exit(_worker(sys.argv[1]))",
            str(tmp / "spec.json"),
        ]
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
        result = json.loads(rpath.read_text())
    if "error" in result:
        err = result["error"]
        from . import errors

        cls = getattr(errors, err["type"], ProfileError)
        raise (cls if isinstance(cls, type) and issubclass(cls, EdgeBCError) else ProfileError)(err["message"])
    return result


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
    from .dataset import load_dataset

    ds = load_dataset(images)
    return ds.images, f"dataset {images}"


# ---- the report ----------------------------------------------------------------------------


def _bundle_facts(bundle_dir: Path, manifest: dict) -> dict:
    loaded = [a for a in manifest["artifacts"] if a["role"] != "reference"]
    total = sum(p.stat().st_size for p in bundle_dir.rglob("*") if p.is_file())
    return {
        "path": str(bundle_dir),
        "name": manifest.get("name", bundle_dir.name),
        "kind": manifest["kind"],
        "precision": manifest.get("precision", "fp32"),
        "image_spec": manifest["image_spec"],
        "artifacts": [{k: a[k] for k in ("path", "role", "format", "bytes")} for a in manifest["artifacts"]],
        "size_loaded_bytes": sum(a["bytes"] for a in loaded),
        "size_bundle_bytes": total,
    }


def _host_facts() -> dict:
    import psutil

    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
    return {
        "machine": platform.machine(),
        "cpu": _cpu_model(),
        "cpus_available": len(cpus),
        "ram_gb": round(psutil.virtual_memory().total / 2**30, 1),
        "loadavg_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "system": platform.platform(terse=True),
    }


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _arch_family(machine: str) -> str:
    m = machine.lower()
    return "aarch64" if m in ("aarch64", "arm64") else "x86_64" if m in ("x86_64", "amd64") else m


def profile_bundle(
    bundle: str | os.PathLike,
    profile: DeviceProfile | str,
    *,
    images: str | os.PathLike | None = None,
    frames_array: np.ndarray | None = None,
    frames: int = 1000,
    min_seconds: float = 2.0,
    warmup: int = 50,
    max_frames: int = 50_000,
) -> dict:
    """Measure ``bundle`` under ``profile`` (a DeviceProfile or a name/path) and judge it against the budgets."""
    prof = profile if isinstance(profile, DeviceProfile) else load_profile(profile)
    bundle_dir = Path(bundle)
    manifest = read_manifest(bundle_dir, verify=True)  # fail fast, in one line, before starting a process
    if frames_array is not None:
        imgs, source = np.asarray(frames_array), "frames passed by the caller"
    else:
        imgs, source = load_frames(images)
    host = _host_facts()
    avail = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
    threads = min(prof.threads, len(avail))
    # Pin to as many cores as the device has when the host has more, so thread pools cannot spread wider.
    cores = prof.default_mode.cores if prof.default_mode else prof.hardware.cores
    pin = avail[:cores] if len(avail) > cores else None
    raw = measure(
        bundle_dir,
        imgs,
        threads=threads,
        frames=frames,
        min_seconds=min_seconds,
        warmup=warmup,
        max_frames=max_frames,
        cpus=pin,
    )

    samples = {k: (np.asarray(v, dtype=np.float64) / 1e6) for k, v in raw["samples_ns"].items()}
    total = samples["preprocess"] + samples["inference"] + samples["postprocess"]
    # Rounded to 0.1 us: the saved samples are what the statistics are computed from, so both agree exactly.
    total = np.round(total, 4)
    samples = {k: np.round(v, 4) for k, v in samples.items()}
    lat = latency_stats(total)
    stages = {k: latency_stats(samples[k]) for k in STAGES}
    mem = raw["memory_kb"]
    peak_mb = mem["end"]["VmHWM"] / 1024
    facts = _bundle_facts(bundle_dir, manifest)

    emul = _emulation(prof, host, threads, pin, raw)
    est = None
    if prof.speed_estimate is not None:
        f = prof.speed_estimate.relative_speed
        est = {
            "relative_speed": f,
            "p50_ms": lat["p50"] / f,
            "p99_ms": lat["p99"] / f,
            "mean_ms": lat["mean"] / f,
            "reference": prof.speed_estimate.reference,
            "source": prof.speed_estimate.source,
            "confidence": prof.speed_estimate.confidence,
            "note": f"ESTIMATE: host latency x 1/{f:g}; assumes this host runs at the reference's per-core speed "
            f"({prof.speed_estimate.reference}) and that the model scales like the benchmark the factor comes from",
        }
    b = prof.budget
    lat_value, lat_basis = (
        (est["p99_ms"], f"estimated for {prof.name} (host p99 x 1/{est['relative_speed']:g})")
        if est
        else (
            lat["p99"],
            "measured on this host"
            + ("" if emul["same_arch"] else f" ({host['machine']}, not {prof.hardware.arch}; no speed estimate)"),
        )
    )
    verdicts = [
        _verdict("latency_p99_ms", lat_value, b.latency_p99_ms, "ms", lat_basis, b.derivation()),
        _verdict(
            "memory_peak_rss_mb",
            peak_mb,
            b.memory_mb,
            "MB",
            f"measured on this host: VmHWM of the policy process (pid {raw['pid']})",
            "peak RSS of the whole policy process",
        ),
        _verdict(
            "model_size_mb",
            facts["size_loaded_bytes"] / 1e6,
            b.model_size_mb,
            "MB",
            "exact: bytes of the artifacts the runtime loads",
            "size on disk",
        ),
    ]
    warnings = _warnings(lat, raw, host, emul)
    return {
        "format": REPORT_FORMAT,
        "format_version": REPORT_VERSION,
        "tool": "edge-profile",
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "bundle": facts,
        "profile": prof.to_dict(),
        "host": host | {"onnxruntime": raw["onnxruntime"]},
        "emulation": emul,
        "inputs": {
            "source": source,
            "unique_frames": int(min(len(imgs), MAX_UNIQUE_FRAMES)),
            "shape": list(np.asarray(imgs).shape[1:]),
            "resized_to_bundle": raw["resized_input"],
        },
        "run": {
            "warmup": warmup,
            "frames_requested": frames,
            "min_seconds": min_seconds,
            "max_frames": max_frames,
            "frames": raw["frames"],
            "seconds": raw["seconds"],
            "stopped_by": raw["stopped_by"],
            "percentile_method": "numpy.percentile 'linear'",
            "timer": "time.perf_counter_ns",
            "units": "latency ms; memory MB = 2**20 bytes (VmHWM kB / 1024); size MB = 10**6 bytes",
        },
        "timing": {
            "import_ms": raw["import_ms"],
            "load_ms": raw["load_ms"],
            "first_inference_ms": raw["first_inference_ms"],
            "latency_ms": lat,
            "stages_ms": stages,
            "throughput_fps": lat["fps"],
            "cpu": raw["cpu"] | {"utilisation_per_thread": raw["cpu"]["utilisation"] / threads},
        },
        "memory": {
            "pid": raw["pid"],
            "profiler_pid": os.getpid(),
            "source": "VmHWM from /proc/<pid>/status of the fresh policy process",
            "peak_rss_mb": peak_mb,
            "rss_after_import_mb": mem["after_import"]["VmRSS"] / 1024,
            "rss_after_load_mb": mem["after_load"]["VmRSS"] / 1024,
            "rss_end_mb": mem["end"]["VmRSS"] / 1024,
            "peak_before_load_mb": mem["after_import"]["VmHWM"] / 1024,
            "raw_kb": mem,
            "heavy_modules_loaded": raw["heavy_modules_loaded"],
        },
        "estimate": est,
        "verdicts": verdicts,
        "pass": all(v["pass"] for v in verdicts),
        "warnings": warnings,
        "samples_ms": {"total": total.tolist(), **{k: samples[k].tolist() for k in STAGES}},
    }


def _verdict(name: str, value: float, limit: float, unit: str, basis: str, what: str) -> dict:
    return {
        "budget": name,
        "what": what,
        "value": value,
        "limit": limit,
        "unit": unit,
        "pass": bool(value <= limit),
        "margin": limit - value,
        "margin_pct": 100.0 * (limit - value) / limit,
        "basis": basis,
    }


def _emulation(prof: DeviceProfile, host: dict, threads: int, pin, raw: dict) -> dict:
    same_arch = _arch_family(host["machine"]) == _arch_family(prof.hardware.arch)
    emulated = [
        f"intra-op threads capped at {threads}"
        + (
            f" (profile asks {prof.threads}; this host offers {host['cpus_available']})"
            if threads < prof.threads
            else " (the profile's value)"
        )
    ]
    if pin:
        emulated.append(f"pinned to {len(pin)} cores {pin} (the device's core count)")
    emulated.append("memory measured against the device budget (same runtime, same model)")
    not_emulated = []
    if not same_arch:
        not_emulated.append(
            f"CPU: ran on {host['machine']} ({host['cpu']}), not {prof.hardware.arch} ({prof.hardware.cpu})"
        )
        not_emulated.append("memory: native libraries differ in size across architectures; RSS is this host's")
    elif prof.name.split(":")[0] != "cpu-2core":
        not_emulated.append(
            f"CPU speed: this host ({host['cpu']}) is not the device's {prof.hardware.cpu} at "
            f"{prof.hardware.clock_ghz:g} GHz"
        )
    not_emulated.append("thermal throttling, power mode clocks and other processes on the device")
    if prof.speed_estimate is not None:
        est = prof.speed_estimate
        lat = f"latency scaled by the profile's speed estimate {est.relative_speed:g} (an estimate, {est.confidence})"
    else:
        lat = "latency as measured on this host (no scaling)"
    summary = (
        f"ran on this {host['machine']} host ({host['cpu']}, {host['cpus_available']} cores) with {threads} "
        f"thread{'s' if threads != 1 else ''}; {lat}"
    )
    return {
        "summary": summary,
        "same_arch": same_arch,
        "threads_requested": prof.threads,
        "threads_used": threads,
        "cpus_pinned": pin,
        "cpus_seen_by_policy": raw.get("cpus"),
        "emulated": emulated,
        "not_emulated": not_emulated,
    }


def _warnings(lat: dict, raw: dict, host: dict, emul: dict) -> list[str]:
    w = []
    if lat["cov"] > NOISY_COV:
        w.append(
            f"noisy run: coefficient of variation {lat['cov']:.2f} > {NOISY_COV} - latency figures are not "
            "trustworthy; "
            "rerun on a quiet machine or with more --min-seconds"
        )
    if raw["seconds"] < SHORT_SECONDS:
        w.append(
            f"short run: {raw['seconds']:.2f} s of timed frames (< {SHORT_SECONDS:g} s); use --min-seconds >= "
            f"{SHORT_SECONDS:g}"
        )
    if lat["n"] < 100:
        w.append(f"only {lat['n']} frames: p99 needs >= 100 frames to mean anything, p99.9 >= 1000")
    elif lat["n"] < 1000:
        w.append(f"{lat['n']} frames: p99.9 needs >= 1000 frames; it is the maximum of the tail here")
    if raw["stopped_by"] == "max_frames":
        w.append(f"stopped at --max-frames ({raw['frames']}) before --min-seconds elapsed")
    if host.get("loadavg_1m") is not None and host["loadavg_1m"] > 0.5 * host["cpus_available"]:
        w.append(
            f"the host was busy (1-min load average {host['loadavg_1m']} on {host['cpus_available']} cores): "
            "other processes compete for the cores"
        )
    if raw["resized_input"]:
        w.append("the input frames were resized to the bundle's image size: the resize is timed as preprocessing")
    if emul["threads_used"] < emul["threads_requested"]:
        w.append(
            f"the profile asks for {emul['threads_requested']} threads but only {emul['threads_used']} cores are "
            "available here"
        )
    return w


# ---- rendering -----------------------------------------------------------------------------


def summary_table(report: dict) -> str:
    """The people-facing table (Markdown, readable in a terminal too)."""
    lat, st, t, m = report["timing"]["latency_ms"], report["timing"]["stages_ms"], report["timing"], report["memory"]
    est = report["estimate"]
    rows = [
        ("load", f"{t['load_ms']:.1f} ms"),
        ("first inference", f"{t['first_inference_ms']:.2f} ms"),
        ("frames timed", f"{lat['n']} in {report['run']['seconds']:.2f} s (warm-up {report['run']['warmup']})"),
        ("latency mean ± std", f"{lat['mean']:.4f} ± {lat['std']:.4f} ms (CoV {lat['cov']:.2f})"),
        ("latency min / max", f"{lat['min']:.4f} / {lat['max']:.4f} ms"),
        ("p50 / p90 / p95", f"{lat['p50']:.4f} / {lat['p90']:.4f} / {lat['p95']:.4f} ms"),
        ("p99 / p99.9", f"{lat['p99']:.4f} / {lat['p99_9']:.4f} ms"),
        ("throughput", f"{lat['fps']:.0f} FPS (single stream)"),
        ("stages (mean)", " / ".join(f"{k} {st[k]['mean']:.4f}" for k in STAGES) + " ms"),
        ("CPU utilisation", f"{100 * t['cpu']['utilisation']:.0f}% of one core"),
        ("peak RSS (policy process)", f"{m['peak_rss_mb']:.1f} MB (pid {m['pid']}, VmHWM)"),
        ("size on disk (loaded)", f"{report['bundle']['size_loaded_bytes'] / 1e6:.3f} MB"),
    ]
    if est:
        rows.append(
            (
                f"ESTIMATED on {report['profile']['name']}",
                f"p50 {est['p50_ms']:.3f} ms, p99 {est['p99_ms']:.3f} ms "
                f"(host x 1/{est['relative_speed']:g}; {est['confidence']} estimate)",
            )
        )
    out = [
        "| measure | value |",
        "|---|---|",
        *(f"| {a} | {b} |" for a, b in rows),
        "",
        "| budget | value | limit | margin | verdict | basis |",
        "|---|---|---|---|---|---|",
    ]
    for v in report["verdicts"]:
        out.append(
            f"| {v['budget']} | {v['value']:.3f} {v['unit']} | {v['limit']:g} {v['unit']} | "
            f"{v['margin']:+.3f} {v['unit']} ({v['margin_pct']:+.0f}%) | {'PASS' if v['pass'] else 'FAIL'} | "
            f"{v['basis']} |"
        )
    return "\n".join(out)


def render_markdown(report: dict) -> str:
    p, b, e = report["profile"], report["bundle"], report["emulation"]
    lines = [
        f"# edge-profile: {b['name']} on {p['name']}",
        "",
        f"Bundle `{b['path']}` ({b['kind']}, {b['precision']}), profile **{p['name']}** — {p['description']}",
        "",
        f"**Verdict: {'PASS' if report['pass'] else 'FAIL'}**",
        "",
        summary_table(report),
        "",
        "## What was and was not emulated",
        "",
        f"{e['summary']}.",
        "",
        *(f"- emulated: {x}" for x in e["emulated"]),
        *(f"- not emulated: {x}" for x in e["not_emulated"]),
        "",
    ]
    if report["estimate"]:
        lines += [
            f"Latency on the device is an estimate, not a measurement: {report['estimate']['note']}. "
            f"Source: {report['estimate']['source']}.",
            "",
        ]
    lines += [
        "## Budgets",
        "",
        f"- latency: {p['budget']['derivation']}",
        f"- memory: {p['budget']['memory_mb']:g} MB peak RSS",
        f"- size: {p['budget']['model_size_mb']:g} MB on disk",
        f"- why: {p['budget']['rationale']}",
        "",
    ]
    if report["warnings"]:
        lines += ["## Warnings", "", *(f"- {w}" for w in report["warnings"]), ""]
    lines += [
        f"Inputs: {report['inputs']['source']} ({report['inputs']['unique_frames']} distinct frames, cycled). "
        f"Host: {report['host']['cpu']}, onnxruntime {report['host']['onnxruntime']}. Raw samples in profile.json.",
        "",
    ]
    return "\n".join(lines)


def plot_histogram(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.asarray(report["samples_ms"]["total"])
    lat = report["timing"]["latency_ms"]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    # Log-spaced bins on a log axis: a latency tail spans decades, and linear bins hide it.
    lo, hi = max(float(x.min()), 1e-4), max(float(x.max()), 2e-4)
    ax.hist(x, bins=np.geomspace(lo, hi * 1.001, 80), color="#4477aa")
    ax.set_xscale("log")
    for k, c in (("p50", "#228833"), ("p99", "#ee6677")):
        ax.axvline(lat[k], color=c, ls="--", label=f"{k} {lat[k]:.4f} ms")
    est = report["estimate"]
    limit = report["profile"]["budget"]["latency_p99_ms"]
    host_limit = limit * est["relative_speed"] if est else limit
    if host_limit <= hi * 10:
        ax.axvline(
            host_limit, color="k", label=f"p99 budget{' (scaled to this host)' if est else ''} {host_limit:.3f} ms"
        )
    ax.set_yscale("log")
    ax.set_xlabel("latency per frame on this host (ms, log scale)")
    ax.set_ylabel("frames")
    ax.set_title(f"{report['bundle']['name']} — {report['profile']['name']} ({lat['n']} frames)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_report(report: dict, out_dir: str | os.PathLike) -> Path:
    """profile.json, profile.md and latency_hist.png, written together or not at all."""
    with staged_dir(out_dir) as tmp:
        atomic_write_json(tmp / "profile.json", report)
        atomic_write_text(tmp / "profile.md", render_markdown(report))
        plot_histogram(report, tmp / "latency_hist.png")
    return Path(out_dir)


# ---- CLI -----------------------------------------------------------------------------------


#: How ``edge-profile --out`` recognises an earlier profile folder it may replace.
PROFILE_OUTPUT = OutputKind("profile", "profile.json", REPORT_FORMAT)


def _main(argv: Sequence[str] | None) -> int:
    ap = ArgumentParser(prog="edge-profile", description=__doc__.split("\n\n")[0])
    ap.add_argument("bundle", nargs="?", help="exported bundle folder (made by edge-export)")
    ap.add_argument(
        "--profile",
        default="cpu-2core",
        help="device profile: a packaged name (NAME or NAME:POWER_MODE, see --list) or a .toml path",
    )
    ap.add_argument(
        "--images",
        help="dataset folder or labels CSV whose path images are the inputs (default: the packaged sample frames)",
    )
    # Fewer than 100 frames make a p99 verdict meaningless (see _warnings), so the CLI does not offer it.
    ap.add_argument("--frames", type=int_in(100, 10_000_000), default=1000, help="timed frames (at least)")
    ap.add_argument(
        "--min-seconds",
        type=float_in(0, 3600),
        default=2.0,
        help="timed duration (at least); the longer of the two wins",
    )
    ap.add_argument(
        "--warmup", type=int_in(0, 1_000_000), default=50, help="untimed warm-up frames after the first inference"
    )
    ap.add_argument(
        "--max-frames",
        type=int_in(100, 10_000_000),
        default=50_000,
        help="hard cap on timed frames (keeps profile.json small)",
    )
    ap.add_argument("--out", help="output folder; None = ./profile-<bundle>-<profile>")
    ap.add_argument("--force", action="store_true", help="replace an --out folder that is not a profile")
    ap.add_argument("--strict", action="store_true", help="exit 1 when any budget verdict fails")
    ap.add_argument("--list", action="store_true", help="list the packaged device profiles and exit")
    args = ap.parse_args(argv)
    if args.list:
        for n in profile_names():
            p = load_profile(n)
            modes = ", ".join(m.name for m in p.power_modes) or "-"
            est = f"speed estimate {p.speed_estimate.relative_speed:g}" if p.speed_estimate else "no speed estimate"
            print(
                f"{n:17s} {p.threads} threads; {p.budget.derivation()}; {p.budget.memory_mb:g} MB; "
                f"{p.budget.model_size_mb:g} MB on disk; power modes: {modes}; {est}\n{'':17s} {p.description}"
            )
        return 0
    if not args.bundle:
        ap.error("the bundle argument is required")
    prof = load_profile(args.profile)
    if not Path(args.bundle).exists():
        raise BundleError(f"bundle not found: {args.bundle}")
    name = read_manifest(args.bundle, verify=False).get("name", Path(args.bundle).name)
    out = Path(args.out or f"profile-{name}-{prof.name.replace(':', '-')}")
    check_output_dir(out, PROFILE_OUTPUT, inputs=[args.bundle, args.images, args.profile], force=args.force)
    report = profile_bundle(
        args.bundle,
        prof,
        images=args.images,
        frames=args.frames,
        min_seconds=args.min_seconds,
        warmup=args.warmup,
        max_frames=args.max_frames,
    )
    write_report(report, out)
    print(f"{report['bundle']['name']} on {prof.name}: {report['emulation']['summary']}")
    print(summary_table(report))
    for w in report["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    print(f"verdict: {'PASS' if report['pass'] else 'FAIL'}; wrote {out}/profile.json, profile.md, latency_hist.png")
    return 1 if args.strict and not report["pass"] else 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("edge-profile", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
