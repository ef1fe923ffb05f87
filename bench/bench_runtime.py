"""Single-frame latency of ``Policy.act`` for edgecnn fp32, int8 and hybrid bundles at 1 and 2 threads,
the Python overhead around the model, and the tree head alone.

Targets: int8 edgecnn p99 <= 1 ms at one thread; tree head <= 50 us per prediction.
Without ``--ckpt`` a small edgecnn is trained inline on synthetic path images (edgebc.testing.synthpaths)
and an XGBoost head fitted on its embeddings; ``--ckpt RUN`` uses a real run folder instead
(with head.xgb.json beside it for the hybrid).

    python -m bench.bench_runtime [--quick] [--ckpt RUN] [--frames 2000]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import write_result
from edgebc.runtime.tables import markdown_table


def train_inline(root: Path, n: int, epochs: int) -> Path:
    """A run folder with policy.pt (mlp) and a sibling with an XGBoost head (100 rounds, depth 4) on the same net."""
    from edgebc.testing.tinymodels import write_tiny_runs

    write_tiny_runs(root, n=n, epochs=epochs, rounds=100, max_depth=4)
    return root


def percentiles(samples_s: list[float], scale: float = 1e3) -> dict:
    """The profiler's latency statistics of samples in seconds, scaled (1e3: ms, 1e6: us)."""
    from edgebc.runtime.profiler import latency_stats

    return latency_stats(np.asarray(samples_s) * scale)


def time_policy(bundle: Path, threads: int, frames: np.ndarray, n: int, warmup: int) -> dict:
    from edgebc.runtime import load

    policy = load(bundle, threads=threads, allow_native=True)  # bundles this benchmark exported itself
    for i in range(warmup):
        policy.act(frames[i % len(frames)])
    act, model = [], []
    x = np.empty((1, 1, *frames.shape[1:]), np.float32)
    for i in range(n):
        img = frames[i % len(frames)]
        t0 = time.perf_counter()
        policy.act(img)
        act.append(time.perf_counter() - t0)
    # The model alone, on the same frames: what act() costs beyond it is Python overhead.
    for i in range(n):
        np.copyto(x[0, 0], frames[i % len(frames)], casting="unsafe")
        t0 = time.perf_counter()
        policy.backend.predict_proba(x)
        model.append(time.perf_counter() - t0)
    a, m = percentiles(act), percentiles(model)
    return {"act_ms": a, "model_ms": m, "python_overhead_ms_p50": a["p50"] - m["p50"],
            "engine": getattr(policy.backend, "engine", "onnxruntime")}


def time_tree_head(bundle: Path, frames: np.ndarray, n: int, warmup: int) -> dict:
    """The tree head alone, one embedding per prediction, through the backend's own engine."""
    from edgebc.runtime import load

    policy = load(bundle, threads=1, allow_native=True)
    be = policy.backend
    embs = be.embed(frames[:64, None].astype(np.float32))
    for i in range(warmup):
        be.predict_head(embs[i % 64][None])
    ts = []
    for i in range(n):
        e = embs[i % 64][None]
        t0 = time.perf_counter()
        be.predict_head(e)
        ts.append(time.perf_counter() - t0)
    return {"engine": be.engine, "us": percentiles(ts, 1e6), "num_tree": policy.manifest["tree_head"]["num_tree"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: fewer frames, smaller training")
    ap.add_argument(
        "--ckpt", default=None, help="run folder with policy.pt (mlp head); head.xgb.json beside it enables the hybrid"
    )
    ap.add_argument("--frames", type=int, default=None, help="timed frames per case (default 2000, 300 with --quick)")
    args = ap.parse_args(argv)
    n = args.frames or (300 if args.quick else 2000)
    warmup = 50 if args.quick else 300

    from edgebc.export import export_bundle
    from edgebc.testing.synthpaths import make_arrays, write_dataset

    results, cases = {}, {}
    with tempfile.TemporaryDirectory(prefix="bench-runtime-") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        if args.ckpt:
            mlp_run, xgb_run = (
                Path(args.ckpt),
                Path(args.ckpt) if (Path(args.ckpt) / "head.xgb.json").exists() else None,
            )
        else:
            train_inline(tmp / "runs", 1000 if args.quick else 3000, 4 if args.quick else 8)
            mlp_run, xgb_run = tmp / "runs" / "mlp", tmp / "runs" / "xgb"
        calib = write_dataset(tmp / "calib", n=300, seed=1)
        held = write_dataset(tmp / "held", n=400, seed=2)
        frames = make_arrays(512, 3)[0]  # real-looking path images, not zeros
        train_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        b = tmp / "bundles"
        if not args.ckpt or xgb_run != mlp_run:
            export_bundle(mlp_run, b / "fp32", parity=held)
            export_bundle(mlp_run, b / "int8", int8=True, calib=calib, parity=held)
            cases |= {"edgecnn_fp32": b / "fp32", "edgecnn_int8": b / "int8"}
        if xgb_run is not None:
            export_bundle(xgb_run, b / "hybrid", parity=held)
            export_bundle(xgb_run, b / "hybrid_gtil", parity=held, compile_trees=False)
            cases["edgecnn_hybrid"] = b / "hybrid"
        export_s = time.perf_counter() - t0
        for name, bundle in cases.items():
            for threads in (1, 2):
                results[f"{name}@{threads}t"] = time_policy(bundle, threads, frames, n, warmup)
        tree = {}
        if "edgecnn_hybrid" in cases:
            for bundle in (b / "hybrid", b / "hybrid_gtil"):
                r = time_tree_head(bundle, frames, n, warmup)
                tree[r["engine"]] = r
        sizes = {name: sum(p.stat().st_size for p in bundle.iterdir()) for name, bundle in cases.items()}

    int8_1t = results.get("edgecnn_int8@1t", {}).get("act_ms", {}).get("p99")
    tree_p50 = tree.get("tl2cgen", {}).get("us", {}).get("p50")
    out = {
        "quick": args.quick,
        "frames_per_case": n,
        "warmup": warmup,
        "ckpt": args.ckpt or "trained inline",
        "setup_s": {"train_and_data": round(train_s, 1), "export": round(export_s, 1)},
        "cases": results,
        "tree_head": tree,
        "bundle_bytes": sizes,
        "targets": {
            "int8_p99_ms_1t": {"target": 1.0, "measured": int8_1t, "met": int8_1t is not None and int8_1t <= 1.0},
            "tree_head_us": {
                "target": 50.0,
                "measured_p50": tree_p50,
                "met": tree_p50 is not None and tree_p50 <= 50.0,
            },
        },
    }
    rows = [
        (k, f"{r['act_ms']['p50']:.3f}", f"{r['act_ms']['p99']:.3f}", f"{r['model_ms']['p50']:.3f}",
         f"{r['python_overhead_ms_p50']:.3f}", r["engine"])
        for k, r in results.items()
    ]
    header = ("case", "act p50 ms", "act p99 ms", "model p50 ms", "python overhead p50 ms", "engine")
    print(markdown_table(header, rows, align="lrrrrl"))
    for e, r in tree.items():
        print(f"tree head ({e}, {r['num_tree']} trees): p50 {r['us']['p50']:.1f} us, p99 {r['us']['p99']:.1f} us")
    write_result("runtime", out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
