"""edgecnn (int8, fp32, hybrid) side by side with the paper's backbones (ResNet50, MobileNetV3-L, ViT-B/14 + MLP).

One run on this machine, one thread count, one path for all: PolicyNet -> save_checkpoint ->
export_bundle -> runtime.load -> the profiler's fresh-subprocess measurement (edgebc.runtime.profiler.measure)
on the packaged sample path images. Weights are UNTRAINED (seeded init; the XGBoost head is fitted on
untrained embeddings): this times and weighs the models, it says nothing about how well they drive.
The paper's ResNet50+MLP figures are quoted, labelled as the paper's, never mixed with ours.

Targets: edgecnn int8 >= 100x faster than ResNet50+MLP at p50, <= 100 MB peak RSS for the
whole policy process, <= 1 MB on disk.

    python -m bench.bench_side_by_side [--quick] [--threads 2] [--keep DIR]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import RESULTS, write_result
from edgebc.runtime.tables import markdown_table

#: The reference paper's best model on its host (i7-12700KF), quoted for context only.
PAPER = {"model": "ResNet50 + MLP", "host": "Intel i7-12700KF (the paper's)", "latency_ms_per_frame": 44.7,
         "ram_gb": 1.55, "disk_mb": 94.0, "note": "the paper's own figures, not measured here"}
BASELINE = "resnet50+mlp"
TARGETS = {"speedup_p50_min": 100.0, "peak_rss_mb_max": 100.0, "disk_mb_max": 1.0}

# name -> (backbone, head, int8); the torchvision models run at the paper's 224x224 input (resized inside the graph).
MODELS = {
    "edgecnn-int8": ("edgecnn", "mlp", True),
    "edgecnn-fp32": ("edgecnn", "mlp", False),
    "edgecnn-hybrid-int8": ("edgecnn", "xgboost", True),
    BASELINE: ("resnet50", "mlp", False),
    "mobilenet_v3_large+mlp": ("mobilenet_v3_large", "mlp", False),
    "vit_b14+mlp": ("vit_b14", "mlp", False),
}


def make_checkpoint(root: Path, backbone: str, head: str, images: np.ndarray, actions: np.ndarray) -> Path:
    import torch

    from edgebc.bc.checkpoint import XGB_HEAD, save_checkpoint
    from edgebc.bc.model import PolicyNet
    from edgebc.runtime.imagespec import ImageSpec

    torch.manual_seed(0)
    net = PolicyNet(backbone).eval()
    meta = {"bench": "side_by_side", "trained": False}
    if head == "xgboost":
        import xgboost as xgb

        with torch.no_grad():
            emb = net.embed(torch.from_numpy(images[:, None].astype(np.float32))).numpy()
        booster = xgb.train({"objective": "multi:softprob", "num_class": 4, "tree_method": "hist", "max_depth": 4,
                             "nthread": 2, "seed": 0}, xgb.DMatrix(emb, label=actions), 100)
        root.mkdir(parents=True, exist_ok=True)
        booster.save_model(str(root / XGB_HEAD))
        meta["head"] = "xgboost"
    return save_checkpoint(root / "policy.pt", net, ImageSpec(), **meta)


def run(args) -> dict:
    from edgebc.export import export_bundle
    from edgebc.runtime.profiler import latency_stats, measure, sample_frames
    from edgebc.testing.synthpaths import make_arrays, write_dataset

    frames, frames_source = sample_frames()
    names = [n for n in MODELS if not (args.quick and n == "vit_b14+mlp")]
    if args.only:
        names = [n for n in names if n in args.only or n == BASELINE]
    tmp = None if args.keep else tempfile.TemporaryDirectory(prefix="edgebc-sbs-")
    work = Path(args.keep or tmp.name)
    calib = write_dataset(work / "calib", n=200, seed=1, episodes=4)  # int8 calibration + parity frames
    train_x, train_y = make_arrays(400, seed=2)
    rows = {}
    for name in names:
        backbone, head, int8 = MODELS[name]
        big = backbone != "edgecnn"
        t0 = time.perf_counter()
        ckpt = make_checkpoint(work / "ckpt" / name, backbone, head, train_x, train_y)
        manifest = export_bundle(ckpt, work / "bundles" / name, int8=int8, calib=calib if int8 else None,
                                 parity=calib, parity_size=16 if big else 200, min_agreement=0.0, name=name)
        export_s = time.perf_counter() - t0
        n, secs = ((10, 0.0) if big else (300, 1.0)) if args.quick else ((60, 5.0) if big else (3000, 5.0))
        if backbone == "vit_b14":
            n = 20
        print(
            f"[{name}] exported in {export_s:.0f} s; timing {n}+ frames / {secs:g}+ s at {args.threads} threads",
            flush=True,
        )
        raw = measure(  # allow_native: this benchmark compiled the hybrid's tree library itself
            work / "bundles" / name, frames, threads=args.threads, frames=n, min_seconds=secs, warmup=3 if big else 50,
            allow_native=True,
        )
        total = (
            np.asarray(raw["samples_ns"]["preprocess"])
            + np.asarray(raw["samples_ns"]["inference"])
            + np.asarray(raw["samples_ns"]["postprocess"])
        ) / 1e6
        lat = latency_stats(total)
        loaded = [a for a in manifest["artifacts"] if a["role"] != "reference"]
        rows[name] = {
            "backbone": backbone,
            "head": head,
            "precision": manifest["precision"],
            "kind": manifest["kind"],
            "input": "64x64 path image" + (", resized to 224x224 inside the graph" if big else ""),
            "parameters": manifest["model"]["parameters"],
            "frames": lat["n"],
            "seconds": raw["seconds"],
            "p50_ms": lat["p50"],
            "p99_ms": lat["p99"],
            "mean_ms": lat["mean"],
            "cov": lat["cov"],
            "load_ms": raw["load_ms"],
            "first_inference_ms": raw["first_inference_ms"],
            "peak_rss_mb": raw["memory_kb"]["end"]["VmHWM"] / 1024,
            "rss_after_import_mb": raw["memory_kb"]["after_import"]["VmRSS"] / 1024,
            "disk_mb": sum(a["bytes"] for a in loaded) / 1e6,
            "artifacts": [a["path"] for a in loaded],
            "parity_bundle_agreement": manifest["parity"]["checks"]["bundle"]["agreement"],
            "export_s": export_s,
            "pid": raw["pid"],
        }
        print(
            f"[{name}] p50 {lat['p50']:.3f} ms  p99 {lat['p99']:.3f} ms  peak RSS {rows[name]['peak_rss_mb']:.1f} MB  "
            f"disk {rows[name]['disk_mb']:.3f} MB",
            flush=True,
        )
    if tmp is not None:
        tmp.cleanup()
    base = rows[BASELINE]
    for r in rows.values():
        r["vs_resnet50"] = {
            "speedup_p50": base["p50_ms"] / r["p50_ms"],
            "speedup_p99": base["p99_ms"] / r["p99_ms"],
            "rss_ratio": r["peak_rss_mb"] / base["peak_rss_mb"],
            "disk_ratio": r["disk_mb"] / base["disk_mb"],
        }
    targets = {}
    e = rows.get("edgecnn-int8")
    if e is not None:  # absent only when --only left it out
        targets = {
            "speedup_p50": {
                "value": e["vs_resnet50"]["speedup_p50"],
                "target": f">= {TARGETS['speedup_p50_min']:g}x",
                "pass": e["vs_resnet50"]["speedup_p50"] >= TARGETS["speedup_p50_min"],
            },
            "peak_rss_mb": {
                "value": e["peak_rss_mb"],
                "target": f"<= {TARGETS['peak_rss_mb_max']:g} MB",
                "pass": e["peak_rss_mb"] <= TARGETS["peak_rss_mb_max"],
            },
            "disk_mb": {
                "value": e["disk_mb"],
                "target": f"<= {TARGETS['disk_mb_max']:g} MB",
                "pass": e["disk_mb"] <= TARGETS["disk_mb_max"],
            },
        }
    import onnxruntime

    return {
        "quick": args.quick,
        "threads": args.threads,
        "weights": "untrained (seeded init): timing and size only",
        "inputs": frames_source,
        "onnxruntime": onnxruntime.__version__,
        "method": "edgebc.runtime.profiler.measure: fresh subprocess per bundle, single stream, VmHWM peak RSS",
        "models": rows,
        "targets_edgecnn_int8": targets,
        "paper_reference": PAPER,
        "load_average_at_start": LOAD_AT_START,
    }


# The 1-min load average when the module starts: a busy host shows up in the result, not in a fixed caveat.
LOAD_AT_START = round(os.getloadavg()[0], 2)


def markdown(res: dict) -> str:
    out = [
        f"## Side by side at {res['threads']} threads ({res['weights']})",
        "",
    ]
    header = ("model", "precision", "p50 ms", "p99 ms", "peak RSS MB", "disk MB", "p50 speedup vs ResNet50",
              "RSS vs ResNet50", "disk vs ResNet50")
    rows = []
    for name, r in res["models"].items():
        v = r["vs_resnet50"]
        rows.append((name, r["precision"], f"{r['p50_ms']:.3f}", f"{r['p99_ms']:.3f}", f"{r['peak_rss_mb']:.1f}",
                     f"{r['disk_mb']:.3f}", f"{v['speedup_p50']:.1f}x", f"{v['rss_ratio']:.2f}",
                     f"{v['disk_ratio']:.4f}"))
    p = res["paper_reference"]
    rows.append((f"*{p['model']}: the paper's figures, {p['host']}, not measured here*", "fp32",
                 f"*{p['latency_ms_per_frame']} (per frame)*", "–", f"*{p['ram_gb']} GB*", f"*{p['disk_mb']:g}*",
                 "–", "–", "–"))
    out.append(markdown_table(header, rows))
    out += [
        "",
        f"Paper's figures (for reference, not measured here): {p['model']} on {p['host']}: "
        f"{p['latency_ms_per_frame']} ms/frame, {p['ram_gb']} GB RAM, {p['disk_mb']:g} MB on disk.",
        "",
        "Targets for edgecnn int8: "
        + (
            "; ".join(
                f"{k} {t['value']:.3g} ({t['target']}) {'PASS' if t['pass'] else 'FAIL'}"
                for k, t in res["targets_edgecnn_int8"].items()
            )
            or "not run"
        ),
        "",
        f"1-min load average at the start of the run: {res['load_average_at_start']} on {os.cpu_count()} cores.",
        "",
    ]
    return "\n".join(out)


def plot(res: dict, path: Path) -> None:
    """Three log-scale bar charts (p50 latency, peak RSS, disk), one bar per model, the targets as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(res["models"])
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), dpi=100)
    for ax, (key, label, target, log) in zip(
        axes,
        [
            ("p50_ms", "p50 latency (ms, log)", None, True),
            ("peak_rss_mb", "peak RSS of the policy process (MB)", TARGETS["peak_rss_mb_max"], False),
            ("disk_mb", "size on disk (MB, log)", TARGETS["disk_mb_max"], True),
        ],
    ):
        vals = [res["models"][n][key] for n in names]
        ax.barh(names, vals, color=["#228833" if n.startswith("edgecnn") else "#4477aa" for n in names])
        if log:
            ax.set_xscale("log")
        ax.set_xlabel(label)
        if target:
            ax.axvline(target, color="k", ls="--", lw=1, label=f"target {target:g}")
            ax.legend(fontsize=8)
        ax.invert_yaxis()
    for ax in axes[1:]:
        ax.set_yticklabels([])
    fig.suptitle(
        f"edgebc side by side, {res['threads']} threads, untrained weights, load {res['load_average_at_start']:.2f} "
        "at start",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames, skip vit_b14")
    ap.add_argument("--threads", type=int, default=2, help="intra-op threads for every model (the same for all)")
    ap.add_argument("--keep", help="keep checkpoints and bundles in this folder (default: a temp folder)")
    ap.add_argument("--only", nargs="*", help="model names to run (the ResNet50 baseline always runs)")
    args = ap.parse_args(argv)
    res = run(args)
    from edgebc.runtime.atomic import atomic_write_text

    md = markdown(res)
    name = "side_by_side" if not args.only else "side_by_side_partial"  # a subset never overwrites the full result
    write_result(name, res)
    atomic_write_text(RESULTS / f"{name}.md", md)
    plot(res, RESULTS / f"{name}.png")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
