"""GPU check: a bundle on onnxruntime's CUDA and TensorRT providers against CPU, on a machine with an NVIDIA GPU.

Needs ``onnxruntime-gpu`` in place of ``onnxruntime`` (same import name) and the CUDA/cuDNN (and
TensorRT) libraries it links against; the ``nvidia-*-cu12`` wheels provide them. Every case runs in
the profiler's fresh measuring process with ``strict`` on, so a provider that falls back to CPU is
reported as an error instead of a CPU figure under a GPU label, and a GPU provider must first
reproduce the bundle's recorded parity outputs. Writes bench/results/gpu_check.json.

    pip install onnxruntime-gpu 'edgebc[export]'     # or: pip install edgebc && pip install onnxruntime-gpu
    python -m bench.gpu_check                        # the toy bundle, and a 224x224 MobileNetV3 PolicyNet
    python -m bench.gpu_check --bundle BUNDLE ...    # your own bundles
    python -m bench.gpu_check --quick                # fewer frames

Cases: cpu, cuda, tensorrt (fp32), tensorrt+fp16, each where this onnxruntime offers the provider;
the TensorRT engine cache goes to a temporary folder, so ``load_ms`` includes the engine build.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.common import write_result

CASES = {
    "cpu": {"providers": ("cpu",)},
    "cuda": {"providers": ("cuda", "cpu")},
    "tensorrt": {"providers": ("tensorrt", "cuda", "cpu")},
    "tensorrt_fp16": {"providers": ("tensorrt", "cuda", "cpu"), "trt_fp16": True},
}


def gpu_facts() -> dict:
    """What nvidia-smi says about the GPU and driver (None fields where it is absent)."""
    smi = shutil.which("nvidia-smi")
    if smi is None:
        return {"nvidia_smi": None}
    q = "name,driver_version,memory.total,compute_cap"
    r = subprocess.run([smi, f"--query-gpu={q}", "--format=csv,noheader"], capture_output=True, text=True)
    return {"nvidia_smi": r.stdout.strip() or r.stderr.strip()[:200]}


def default_bundles(work: Path) -> dict[str, Path]:
    from edgebc.testing.toybundle import write_toy_bundle

    out = {"toy_64x64": write_toy_bundle(work / "toy")}
    try:
        import torch

        from edgebc.bc.reference import policynet_mobilenet_v3
        from edgebc.export.byo import export_torch_model
    except ImportError:  # no torch here: the toy bundle alone
        return out
    torch.manual_seed(0)
    torch.save(policynet_mobilenet_v3().state_dict(), work / "mnv3.pth")
    export_torch_model(
        "edgebc.bc.reference:policynet_mobilenet_v3",
        work / "mnv3.pth",
        work / "mnv3",
        input_spec="224x224,scale=imagenet",
        parity_size=32,
    )
    out["policynet_mobilenet_v3_224"] = work / "mnv3"
    return out


def run_case(bundle: Path, case: dict, frames: int, cache: Path) -> dict:
    from edgebc.runtime.errors import EdgeBCError
    from edgebc.runtime.profiler import latency_stats, measure
    from edgebc.runtime.profiler.measurement import sample_frames
    from edgebc.runtime.providers import ExecutionConfig

    cfg = ExecutionConfig.of(
        ",".join(case["providers"]), trt_fp16=case.get("trt_fp16", False), trt_cache_dir=str(cache), strict=True
    )
    images = sample_frames()[0]
    try:
        raw = measure(bundle, images, threads=None, frames=frames, min_seconds=1.0, warmup=50, providers=cfg)
    except EdgeBCError as e:
        return {"ok": False, "error": f"{type(e).__name__}: {e}"}
    total = [a + b + c for a, b, c in zip(*(raw["samples_ns"][k] for k in ("preprocess", "inference", "postprocess")))]
    return {
        "ok": True,
        "execution": raw["execution"],
        "load_ms": raw["load_ms"],
        "first_inference_ms": raw["first_inference_ms"],
        "latency_ms": latency_stats([t / 1e6 for t in total]),
        "inference_ms": latency_stats([t / 1e6 for t in raw["samples_ns"]["inference"]]),
        "peak_rss_mb": raw["memory_kb"]["end"]["VmHWM"] / 1024,
        "warnings": raw.get("provider_warnings", []),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.gpu_check", description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", action="append", type=Path, help="bundle folder to check (repeatable)")
    ap.add_argument("--frames", type=int, default=1000, help="timed frames per case (at least)")
    ap.add_argument("--quick", action="store_true", help="100 frames per case")
    args = ap.parse_args(argv)
    import onnxruntime as ort

    available = ort.get_available_providers()
    with tempfile.TemporaryDirectory(prefix="gpu-check-") as tmp:
        tmp = Path(tmp)
        bundles = {b.name: b for b in args.bundle} if args.bundle else default_bundles(tmp)
        results = {}
        for name, bundle in bundles.items():
            results[name] = {}
            for case, spec in CASES.items():
                first = {"cuda": "CUDAExecutionProvider", "tensorrt": "TensorrtExecutionProvider"}.get(
                    spec["providers"][0]
                )
                if first and first not in available:
                    results[name][case] = {"ok": False, "error": f"{first} not in this onnxruntime ({available})"}
                    continue
                print(f"{name}: {case}", flush=True)
                results[name][case] = run_case(bundle, spec, 100 if args.quick else args.frames, tmp / "trt-cache")
    for name, cases in results.items():
        cpu = cases["cpu"]["latency_ms"]["p50"] if cases["cpu"].get("ok") else None
        for case, r in cases.items():
            if r.get("ok") and cpu:
                r["speedup_p50_vs_cpu"] = cpu / r["latency_ms"]["p50"]
            line = (
                f"p50 {r['latency_ms']['p50']:.3f} ms, p99 {r['latency_ms']['p99']:.3f} ms, on "
                f"{','.join(r['execution']['used'])}"
                if r.get("ok")
                else r["error"][:160]
            )
            print(f"  {name:28s} {case:14s} {line}")
    write_result(
        "gpu_check",
        {
            "quick": args.quick,
            "onnxruntime": ort.__version__,
            "available_providers": available,
            "gpu": gpu_facts(),
            "cases": {k: v for k, v in CASES.items()},
            "results": results,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
