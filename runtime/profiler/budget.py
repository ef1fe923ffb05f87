"""Judge a measurement against a device profile: the report dict with budgets, verdicts, estimates and warnings."""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..device import DeviceProfile, load_profile
from ..manifest import read_manifest
from .measurement import MAX_UNIQUE_FRAMES, load_frames, measure
from .stats import arch_family, host_facts, latency_stats

REPORT_FORMAT = "edgebc.profile"
REPORT_VERSION = 1
STAGES = ("preprocess", "inference", "postprocess")
#: Above this coefficient of variation the latency figures are flagged as too noisy to trust.
NOISY_COV = 0.25
#: A run shorter than this (timed part) is flagged as too short.
SHORT_SECONDS = 1.0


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
    providers=None,
    on: str | None = None,
    remote_python: str = "python3",
    trusted_keys: Sequence[str | os.PathLike] | None = None,
    allow_native: bool = False,
) -> dict:
    """Measure ``bundle`` under ``profile`` (a DeviceProfile or a name/path) and judge it against the budgets.

    ``on``: a command prefix reaching the device itself (``ssh pi@scooter``); the figures are then
    MEASURED ON DEVICE with the profile's thread count, and no speed estimate is applied.
    """
    prof = profile if isinstance(profile, DeviceProfile) else load_profile(profile)
    bundle_dir = Path(bundle)
    manifest = read_manifest(bundle_dir, verify=True)  # fail fast, in one line, before starting a process
    if frames_array is not None:
        imgs, source = np.asarray(frames_array), "frames passed by the caller"
    else:
        imgs, source = load_frames(images)
    host = host_facts()
    avail = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
    threads = min(prof.threads, len(avail))
    # Pin to as many cores as the device has when the host has more, so thread pools cannot spread wider.
    cores = prof.default_mode.cores if prof.default_mode else prof.hardware.cores
    pin = avail[:cores] if len(avail) > cores else None
    if on:  # the device itself: its own cores, the profile's threads, nothing emulated
        threads, pin = prof.threads, None
    raw = measure(
        bundle_dir,
        imgs,
        threads=threads,
        frames=frames,
        min_seconds=min_seconds,
        warmup=warmup,
        max_frames=max_frames,
        cpus=pin,
        providers=providers,
        on=on,
        remote_python=remote_python,
        trusted_keys=trusted_keys,
        allow_native=allow_native,
    )
    if on:
        host = raw["host"]

    samples = {k: (np.asarray(v, dtype=np.float64) / 1e6) for k, v in raw["samples_ns"].items()}
    total = samples["preprocess"] + samples["inference"] + samples["postprocess"]
    # Rounded to 0.1 us: the saved samples are what the statistics are computed from, so both agree exactly.
    total = np.round(total, 4)
    samples = {k: np.round(v, 4) for k, v in samples.items()}
    lat = latency_stats(total)
    stages = {k: latency_stats(samples[k]) for k in STAGES}
    mem = raw["memory_kb"]
    peak_mb = mem["end"]["VmHWM"] / 1024
    facts = _bundle_facts(bundle_dir, manifest) | {"provenance": raw["provenance"]}

    emul = _emulation(prof, host, threads, pin, raw) if not on else _on_device(prof, host, threads, on, raw)
    est = None
    if prof.speed_estimate is not None and not on:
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
            ("MEASURED ON DEVICE" if on else "measured on this host")
            + ("" if emul["same_arch"] or on else f" ({host['machine']}, not {prof.hardware.arch}; no speed estimate)"),
        )
    )
    verdicts = [
        _verdict("latency_p99_ms", lat_value, b.latency_p99_ms, "ms", lat_basis, b.derivation()),
        _verdict(
            "memory_peak_rss_mb",
            peak_mb,
            b.memory_mb,
            "MB",
            f"{'MEASURED ON DEVICE' if on else 'measured on this host'}: VmHWM of the policy process "
            f"(pid {raw['pid']})",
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
    warnings = raw.get("provider_warnings", []) + _warnings(lat, raw, host, emul)
    return {
        "format": REPORT_FORMAT,
        "format_version": REPORT_VERSION,
        "tool": "edge-profile",
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "bundle": facts,
        "profile": prof.to_dict(),
        "host": host | {"onnxruntime": raw["onnxruntime"]},
        "emulation": emul,
        # Where the latency and memory figures come from: this host (emulating the profile) or the device itself.
        "measured_on": "DEVICE" if on else "host",
        # The execution providers the policy process really ran on (session.get_providers()), with their options.
        "execution": raw.get("execution") or {"used": ["CPUExecutionProvider"]},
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


def _on_device(prof: DeviceProfile, host: dict, threads: int, on: str, raw: dict) -> dict:
    summary = (
        f"MEASURED ON DEVICE through `{on}`: {host['machine']} ({host['cpu']}, {host['cpus_available']} cores), "
        f"{threads} thread{'s' if threads != 1 else ''}, python {raw.get('python')}"
    )
    return {
        "summary": summary,
        "measured_on_device": True,
        "prefix": on,
        "same_arch": arch_family(host["machine"]) == arch_family(prof.hardware.arch),
        "threads_requested": prof.threads,
        "threads_used": threads,
        "cpus_pinned": None,
        "cpus_seen_by_policy": raw.get("cpus"),
        "emulated": [],
        "not_emulated": ["nothing: latency, memory and CPU figures are the device's own"],
    }


def _emulation(prof: DeviceProfile, host: dict, threads: int, pin, raw: dict) -> dict:
    same_arch = arch_family(host["machine"]) == arch_family(prof.hardware.arch)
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
