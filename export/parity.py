"""Parity of an export: does every converted stage decide like the model it came from?

Each check compares a candidate's probabilities with its reference on the same held-out frames:
argmax agreement (the decision) and the largest absolute probability difference.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgebc.runtime.dataset import load_dataset
from edgebc.runtime.errors import DatasetError
from edgebc.runtime.imagespec import PATH_VALUE, STOP_VALUE, ImageSpec


def compare(ref: np.ndarray, cand: np.ndarray, vs: str) -> dict:
    """Agreement of argmax and max |prob diff| of ``cand`` against ``ref`` (both N x 4)."""
    ref, cand = np.asarray(ref, np.float64), np.asarray(cand, np.float64)
    if ref.shape != cand.shape:
        raise ValueError(f"parity: shapes differ {ref.shape} vs {cand.shape}")
    return {"vs": vs, "agreement": float((ref.argmax(1) == cand.argmax(1)).mean()),
            "max_abs_prob_diff": float(np.abs(ref - cand).max())}


@dataclass
class FrameSet:
    """The frames parity runs on, and where they came from (for the manifest)."""

    images: np.ndarray              # N x H x W uint8
    actions: np.ndarray | None      # N labels when known
    source: str
    kind: str                       # parity | split | calibration | probe

    def describe(self) -> dict:
        return {"kind": self.kind, "source": self.source, "frames": int(len(self.images)),
                "labelled": self.actions is not None}


def sample(images: np.ndarray, actions: np.ndarray | None, n: int, seed: int = 0):
    """At most ``n`` frames, a seeded draw without replacement (all of them when there are fewer)."""
    if n <= 0 or len(images) <= n:
        return images, actions
    idx = np.sort(np.random.default_rng(seed).choice(len(images), n, replace=False))
    return images[idx], (actions[idx] if actions is not None else None)


def dataset_frames(path, spec: ImageSpec, n: int, kind: str, files: list[str] | None = None,
                   images_dir=None) -> FrameSet:
    ds = load_dataset(path, images_dir, progress=False)
    if ds.images.shape[1:] != spec.shape:
        raise DatasetError(f"{path}: images are {ds.images.shape[1]}x{ds.images.shape[2]}, "
                           f"the checkpoint expects {spec.height}x{spec.width}")
    images, actions = ds.images, ds.actions
    if files is not None:
        pos = {f: i for i, f in enumerate(ds.files)}
        idx = [pos[f] for f in files if f in pos]
        if not idx:
            raise DatasetError(f"{path}: none of the split's test files are in this dataset")
        images, actions = images[idx], actions[idx]
    images, actions = sample(images, actions, n)
    return FrameSet(images, actions, str(path), kind)


def split_frames(run_dir: Path, meta: dict, spec: ImageSpec, n: int) -> FrameSet | None:
    """The checkpoint's held-out test frames, when its run folder records a split (edge-train's split.json)
    and the dataset it names (split.json, the checkpoint, or metrics.json) is still there; else None."""
    split_path = run_dir / "split.json"
    if not split_path.is_file():
        return None
    try:
        split = json.loads(split_path.read_text())
        files = split["test"]["files"]
    except (ValueError, KeyError, TypeError):
        return None
    metrics_path = run_dir / "metrics.json"
    try:
        metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}
    except ValueError:
        metrics = {}
    train_cfg = meta.get("train_config") or {}
    ds = split.get("dataset") or meta.get("dataset") or train_cfg.get("dataset") or metrics.get("dataset")
    if not ds or not files or not Path(ds).exists():
        return None
    fs = dataset_frames(ds, spec, n, "split", files, images_dir=train_cfg.get("images_dir"))
    fs.source = f"{ds} (test split in {split_path})"
    return fs


def probe_frames(spec: ImageSpec, n: int = 256, seed: int = 0) -> FrameSet:
    """Path-like frames drawn here (random polylines, some with a stop disc) when no dataset is at hand.

    They carry no labels: parity only asks whether two stages decide alike, so any in-distribution
    looking input will do, but a real held-out set (--parity) is better.
    """
    import cv2

    rng = np.random.default_rng(seed)
    h, w = spec.shape
    images = np.zeros((n, h, w), np.uint8)
    for img in images:
        k = spec.n_waypoints
        bend = rng.uniform(-0.6, 0.6) * w
        ys = np.linspace(h - 1, h * rng.uniform(0.2, 0.5), k)
        xs = w / 2 + rng.uniform(-0.08, 0.08) * w + bend * np.linspace(0, 1, k) ** 2
        pts = np.stack([xs, ys], 1).round().astype(np.int32)
        cv2.polylines(img, [pts], False, PATH_VALUE, int(rng.integers(1, 3) * max(1, w // 64)))
        if rng.random() < 0.25:
            cv2.circle(img, tuple(int(v) for v in pts[int(rng.integers(2, k))]), max(2, w // 16), STOP_VALUE, -1)
    return FrameSet(images, None, "synthetic probe path images (no dataset given)", "probe")


def accuracy(probs: np.ndarray, actions: np.ndarray | None) -> float | None:
    return None if actions is None else float((probs.argmax(1) == actions).mean())
