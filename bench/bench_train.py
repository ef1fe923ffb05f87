"""Training benchmark: edgecnn on a 20k-frame dataset (wall time on 2 cores, held-out-route and random-split
test weighted F1 against the paper's 0.996), the XGBoost head on its embeddings, and the reference
backbones on a reduced setting (smaller dataset, input and epochs: labelled as such in the JSON).

    python -m bench.bench_train [--quick] [--frames N] [--dataset DIR] [--no-reference]

The dataset comes from edge-collect when it is installed (``edgebc.simharness.collect``), otherwise
from edgebc.testing.synthpaths; the JSON says which.
"""
from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import write_result

PAPER_WEIGHTED_F1 = 0.996  # the reference paper's best test weighted F1 (random 75/15/10 frame split)
TARGET_F1, TARGET_WALL_S = 0.99, 300.0


def make_dataset(out: Path, frames: int, seed: int = 0) -> dict:
    """A dataset of about ``frames`` frames: edge-collect if present, else the synthetic stand-in."""
    t0 = time.perf_counter()
    if importlib.util.find_spec("edgebc.simharness.collect") is not None:
        cmd = [
            str(Path(sys.executable).parent / "edge-collect"),
            "--out",
            str(out),
            "--frames",
            str(frames),
            "--seed",
            str(seed),
        ]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode == 0:
            return {
                "source": "edge-collect",
                "command": " ".join(cmd[1:]),
                "seconds": round(time.perf_counter() - t0, 1),
            }
        print(f"edge-collect failed ({r.stderr.strip().splitlines()[-1:]}); using synthetic data", file=sys.stderr)
    from edgebc.testing.synthpaths import write_dataset

    write_dataset(out, n=frames, seed=seed, episodes=max(10, frames // 100))
    return {"source": "tests.synthpaths (edge-collect not available)", "seconds": round(time.perf_counter() - t0, 1)}


def augment_label_check(ds_path: Path, n: int = 2000) -> dict:
    """How often the default augmentations change the expert's own label (simharness.expert.label_from_image)."""
    try:
        from edgebc.simharness.drivers.expert import label_from_image
        from edgebc.simharness.world.render import PathRenderer
    except ImportError as e:
        return {"skipped": f"simharness not importable ({e})"}
    import numpy as np
    import torch

    from edgebc.bc.augment import AugmentConfig, augment_batch
    from edgebc.bc.data import load_training_data
    from edgebc.runtime.imagespec import ImageSpec

    ds = load_training_data(ds_path, progress=False)
    spec = ImageSpec.from_dict(ds.meta["image_spec"]) if "image_spec" in ds.meta else ImageSpec()
    r = PathRenderer(spec)
    idx = np.random.default_rng(0).choice(len(ds), min(n, len(ds)), replace=False)
    x, y = torch.from_numpy(ds.images[idx]).float().unsqueeze(1), torch.from_numpy(ds.actions[idx])
    xa, ya = augment_batch(x, y, AugmentConfig(), torch.Generator().manual_seed(0))
    before = np.array([label_from_image(im, r) for im in ds.images[idx]], dtype=object)
    after = np.array([label_from_image(im, r) for im in xa[:, 0].numpy().astype(np.uint8)], dtype=object)
    return {
        "frames": len(idx),
        "dataset_labels_explained_by_image": float(np.mean(before == ds.actions[idx])),
        "augmented_label_changed": float(np.mean(after != ya.numpy())),
    }


def _summary(r, extra: dict | None = None) -> dict:
    m = r.metrics
    return {
        "wall_time_s": m["wall_time_s"],
        "epochs_run": m["epochs_run"],
        "best_epoch": m["best_epoch"],
        "params": m["params"],
        "mflops": m["mflops"],
        "pretrained": m["pretrained"],
        "split": m["split"],
        "frames": m["frames"],
        "test_n": m["test"]["n"],
        "test_accuracy": round(m["test"]["accuracy"], 4),
        "test_weighted_f1": round(m["test"]["weighted"]["f1"], 4),
        "test_macro_f1": round(m["test"]["macro"]["f1"], 4),
        "val_weighted_f1": round(m["val"]["weighted"]["f1"], 4),
        **(extra or {}),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smoke run: 2k frames, 5 epochs, no reference backbones")
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--dataset", default=None, help="use this dataset instead of making one")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-reference", action="store_true", help="skip the reference backbones")
    a = p.parse_args(argv)

    from edgebc.bc.train import TrainConfig, train

    frames = a.frames or (2000 if a.quick else 20000)
    epochs = 5 if a.quick else TrainConfig().epochs
    result: dict = {
        "quick": a.quick,
        "threads": a.threads,
        "targets": {
            "wall_time_s": TARGET_WALL_S,
            "route_test_weighted_f1": TARGET_F1,
            "paper_random_split_weighted_f1": PAPER_WEIGHTED_F1,
        },
    }
    with tempfile.TemporaryDirectory(prefix="bench_train.") as tmp:
        tmp = Path(tmp)
        ds = Path(a.dataset) if a.dataset else tmp / "ds"
        result["dataset"] = {"path": str(ds)} if a.dataset else {"frames": frames, **make_dataset(ds, frames)}

        result["augment_label_check"] = augment_label_check(ds)
        runs = {}
        for split in ("route", "random"):
            cfg = TrainConfig(backbone="edgecnn", epochs=epochs, threads=a.threads, split=split, seed=0)
            r = train(cfg, ds, tmp / f"edgecnn_{split}")
            runs[split] = r
            result[f"edgecnn_mlp_{split}"] = _summary(r, {"epochs": epochs, "batch_size": cfg.batch_size})
        xcfg = TrainConfig(head="xgboost", init=str(runs["route"].checkpoint), epochs=0, threads=a.threads)
        r = train(xcfg, ds, tmp / "edgecnn_xgb_route")
        result["edgecnn_xgboost_route"] = _summary(
            r,
            {
                "note": "XGBoost on the frozen embeddings of edgecnn_mlp_route (its wall time excludes that run)",
                "xgb_rounds_max": xcfg.xgb.n_estimators,
                "xgb_max_depth": xcfg.xgb.max_depth,
            },
        )

        route = result["edgecnn_mlp_route"]
        result["verdict"] = {
            "wall_time_ok": route["wall_time_s"] < TARGET_WALL_S,
            "route_f1_ok": route["test_weighted_f1"] >= TARGET_F1,
            "random_f1_vs_paper": round(result["edgecnn_mlp_random"]["test_weighted_f1"] - PAPER_WEIGHTED_F1, 4),
        }

        reference = {}
        if not (a.quick or a.no_reference):
            # Reduced setting: these are 25M-86M parameter models on 2 CPU cores.
            from edgebc.bc.data import load_training_data
            from edgebc.runtime.dataset import DatasetWriter

            small = tmp / "small"
            src = load_training_data(ds, progress=False)
            step = max(1, len(src) // 600)
            eps = src.episodes
            with DatasetWriter(small, meta={"source": f"every {step}th frame of the benchmark dataset"}) as w:
                for i in range(0, len(src), step):
                    w.add(src.images[i], int(src.actions[i]), episode=str(eps[i]))
            for name, size in (("mobilenet_v3_large", 64), ("resnet50", 64), ("vit_b14", 42)):
                cfg = TrainConfig(
                    backbone=name, input_size=size, epochs=2, batch_size=32, lr=1e-3, threads=a.threads, patience=2
                )
                r = train(cfg, small, tmp / name)
                reference[name] = _summary(
                    r,
                    {
                        "reduced": f"{r.metrics['frames']} frames, input {size} (paper: 224), "
                        f"{cfg.epochs} epochs, from scratch: a cost/plumbing figure, not the paper's accuracy"
                    },
                )
        result["reference_backbones"] = reference or {"skipped": "quick mode or --no-reference"}

    name = "train_quick" if a.quick else "train"
    write_result(name, result)
    print(
        f"edgecnn route: {route['wall_time_s']}s, test weighted F1 {route['test_weighted_f1']} (target {TARGET_F1}); "
        f"random: {result['edgecnn_mlp_random']['test_weighted_f1']} (paper {PAPER_WEIGHTED_F1}); "
        f"xgboost head route: {result['edgecnn_xgboost_route']['test_weighted_f1']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
