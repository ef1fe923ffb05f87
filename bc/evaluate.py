"""Score a trained checkpoint on any dataset with the same metrics edge-train reports."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from edgebc.runtime.errors import DatasetError

from .checkpoint import Checkpoint, CheckpointError, load_checkpoint
from .data import load_training_data
from .inference import batched, xgb_predict
from .metrics import classification_metrics


def predict_proba(ckpt: Checkpoint, images: np.ndarray, *, batch_size: int = 512) -> np.ndarray:
    """N x 4 action probabilities for uint8 N x H x W frames, through the checkpoint's own head
    (the MLP, or for ``head == 'xgboost'`` the backbone embeddings and head.xgb.json)."""
    if images.shape[1:] != ckpt.image_spec.shape:
        raise DatasetError(f"images are {images.shape[1]}x{images.shape[2]}, the checkpoint {ckpt.path} expects "
                           f"{ckpt.image_spec.height}x{ckpt.image_spec.width}")
    X = torch.from_numpy(np.ascontiguousarray(images))
    idx = np.arange(len(images))
    model = ckpt.model.eval()
    if ckpt.head == "xgboost":
        import xgboost as xgb

        if not ckpt.xgb_path.is_file():
            raise CheckpointError(f"{ckpt.path} has an xgboost head but {ckpt.xgb_path} is missing")
        booster = xgb.Booster()
        try:
            booster.load_model(str(ckpt.xgb_path))
        except xgb.core.XGBoostError:
            raise CheckpointError(f"{ckpt.xgb_path} is not a readable XGBoost model; re-train the head") from None
        return xgb_predict(booster, batched(model.embed, X, idx, batch_size).numpy())
    return torch.softmax(batched(model, X, idx, batch_size), 1).numpy()


def evaluate_checkpoint(
    ckpt: str | os.PathLike | Checkpoint,
    dataset: str | os.PathLike,
    *,
    images_dir: str | os.PathLike | None = None,
    batch_size: int = 512,
    progress: bool = True,
) -> dict:
    """Metrics (accuracy, macro/weighted P/R/F1, per class, confusion) of ``ckpt`` on every frame of ``dataset``."""
    if not isinstance(ckpt, Checkpoint):
        ckpt = load_checkpoint(ckpt)
    ds = load_training_data(dataset, images_dir, progress=progress)
    probs = predict_proba(ckpt, ds.images, batch_size=batch_size)
    m = classification_metrics(ds.actions, probs.argmax(1))
    return {
        **m,
        "checkpoint": str(ckpt.path),
        "head": ckpt.head,
        "backbone": ckpt.model.config["backbone"],
        "dataset": str(Path(dataset)),
        "data_hash": ds.content_hash(),
        "trained_on_same_data": ds.content_hash() == ckpt.meta.get("data_hash"),
    }
