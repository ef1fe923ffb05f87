"""Torch-side batch inference, shared by training, offline evaluation and export's parity check."""
from __future__ import annotations

import numpy as np
import torch

from edgebc.runtime.actions import NUM_ACTIONS


def count_params(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


@torch.inference_mode()
def batched(fn, images: torch.Tensor, idx: np.ndarray, batch_size: int) -> torch.Tensor:
    """Apply ``fn`` to uint8 frames ``images[idx]`` in batches of float N x 1 x H x W raw pixels."""
    outs = []
    for s in range(0, len(idx), batch_size):
        xb = images[torch.as_tensor(idx[s : s + batch_size])].float().unsqueeze(1)
        outs.append(fn(xb))
    return torch.cat(outs) if outs else torch.empty(0)


def outputs(fn, images: np.ndarray, batch_size: int = 64) -> np.ndarray:
    """``fn`` (a module or its ``embed``) on every uint8 N x H x W frame, as a numpy array."""
    images = torch.from_numpy(np.ascontiguousarray(images))
    return batched(fn, images, np.arange(len(images)), batch_size).numpy()


def xgb_predict(booster, emb: np.ndarray) -> np.ndarray:
    """N x 4 action probabilities of an XGBoost head on N x D embeddings."""
    import xgboost as xgb

    return booster.predict(xgb.DMatrix(emb)).reshape(len(emb), NUM_ACTIONS)
