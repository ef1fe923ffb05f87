"""Training data: the shared dataset loader plus a decoded-pixel cache, and the train/val/test split.

``--split route`` holds whole episodes out (neighbouring frames of one drive are near-duplicates,
so a random frame split leaks them into the test set); ``--split random`` is the reference
paper's stratified 75/15/10 frame split, for comparison with its tables.
"""
from __future__ import annotations

import hashlib
import io
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgebc.runtime.atomic import atomic_write_bytes
from edgebc.runtime.dataset import Dataset, load_dataset, read_labels, read_meta
from edgebc.runtime.errors import DatasetError

SPLITS = ("route", "random")


def _cache_key(csv_path: Path, root: Path, files: list[str]) -> str:
    """labels.csv bytes plus every image's size and mtime: any edit invalidates the cache."""
    h = hashlib.sha256(csv_path.read_bytes())
    h.update(str(root.resolve()).encode())
    for name in files:
        try:
            st = os.stat(root / name)
        except OSError:
            return ""  # a missing image: let load_dataset name it
        h.update(f"{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


def load_training_data(path: str | os.PathLike, images_dir: str | os.PathLike | None = None, *,
                       cache: bool = True, progress: bool = True) -> Dataset:
    """``load_dataset`` with a decoded-pixel cache (``.edgebc-cache-<key>.npz`` beside labels.csv).

    PNG decoding is done once per dataset version; a read-only dataset folder just skips the cache.
    """
    csv_path, files, actions, ctx = read_labels(path)
    root = Path(images_dir) if images_dir is not None else csv_path.parent
    key = _cache_key(csv_path, root, files) if cache else ""
    cache_path = csv_path.parent / f".edgebc-cache-{key}.npz"
    if key and cache_path.exists():
        try:
            with np.load(cache_path) as z:
                images = z["images"]
            if len(images) == len(files):
                meta = read_meta(csv_path.parent)
                return Dataset(root=root, files=files, images=images, actions=actions, context=ctx, meta=meta)
        except (OSError, ValueError, KeyError):
            pass  # a corrupt cache is rebuilt below
    ds = load_dataset(csv_path, images_dir, progress=progress)
    if key:
        for old in csv_path.parent.glob(".edgebc-cache-*.npz"):
            old.unlink(missing_ok=True)
        buf = io.BytesIO()
        np.savez(buf, images=ds.images)
        try:
            atomic_write_bytes(cache_path, buf.getvalue())
        except OSError:
            pass  # read-only dataset: no cache, still correct
    return ds


@dataclass
class Split:
    """Frame indices of each part, and how they were chosen."""

    kind: str
    seed: int
    train: np.ndarray
    val: np.ndarray
    test: np.ndarray

    def to_dict(self, ds: Dataset) -> dict:
        eps = ds.episodes
        out = {"kind": self.kind, "seed": self.seed}
        for part in ("train", "val", "test"):
            idx = getattr(self, part)
            out[part] = {"n": len(idx), "class_counts": np.bincount(ds.actions[idx], minlength=4).tolist(),
                         "episodes": sorted({str(e) for e in eps[idx]}) if self.kind == "route" else None,
                         "indices": idx.tolist(), "files": [ds.files[i] for i in idx]}
        return out


def make_split(ds: Dataset, kind: str = "route", seed: int = 0, val: float = 0.15, test: float = 0.10) -> Split:
    """Split ``ds`` into train/val/test: whole episodes per part (``route``) or stratified frames (``random``)."""
    y = ds.actions
    idx = np.arange(len(y))
    if kind == "random":
        from sklearn.model_selection import train_test_split

        try:
            rest, te = train_test_split(idx, test_size=test, stratify=y, random_state=seed)
            tr, va = train_test_split(rest, test_size=val / (1 - test), stratify=y[rest], random_state=seed)
        except ValueError as e:
            raise DatasetError(f"{ds.root}: cannot make a stratified random split of {len(y)} frames ({e})") from None
        return Split(kind, seed, np.sort(tr), np.sort(va), np.sort(te))
    if kind != "route":
        raise DatasetError(f"unknown split {kind!r} (choose from {', '.join(SPLITS)})")
    groups = ds.episodes
    n_groups = len(set(groups.tolist()))
    if n_groups < 3:
        raise DatasetError(
            f"{ds.root}: a route split needs at least 3 episodes, the dataset has {n_groups} (use --split random)"
        )
    rest, te = _group_holdout(idx, y, groups, test, seed)
    tr, va = _group_holdout(rest, y[rest], groups[rest], val / (1 - test), seed + 1)
    return Split(kind, seed, np.sort(tr), np.sort(va), np.sort(te))


def _group_holdout(
    idx: np.ndarray, y: np.ndarray, groups: np.ndarray, frac: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Hold out about ``frac`` of the frames as whole groups, class-stratified as far as groups allow."""
    from sklearn.model_selection import StratifiedGroupKFold

    n_groups = len(set(groups.tolist()))
    n_splits = int(min(n_groups, max(2, round(1 / frac))))
    # StratifiedGroupKFold warns when a class has fewer members than folds; harmless here.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        cv = StratifiedGroupKFold(n_splits=n_splits, shuffle=True, random_state=seed)
        keep, hold = next(cv.split(idx, y, groups))
    return idx[keep], idx[hold]
