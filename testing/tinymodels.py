"""Tiny trained models for tests and benchmarks that need a real checkpoint but not the trainer.

A PolicyNet(edgecnn) trained for a few seconds on synthetic path images with a plain torch loop, an
XGBoost head on its embeddings, and run folders in the layout edge-train writes.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def train_tiny(seed: int = 0, n: int = 512, epochs: int = 10):
    """(net in eval mode, images, actions): an edgecnn PolicyNet trained on ``n`` synthetic frames."""
    import torch

    from edgebc.bc.model import PolicyNet
    from edgebc.testing.synthpaths import make_arrays

    torch.manual_seed(seed)
    images, actions = make_arrays(n, seed)
    net = PolicyNet("edgecnn")
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    x = torch.from_numpy(images[:, None].astype(np.float32))
    y = torch.from_numpy(actions)
    for _ in range(epochs):
        net.train()
        perm = torch.randperm(len(y))
        for i in range(0, len(y), 64):
            idx = perm[i:i + 64]
            loss = torch.nn.functional.cross_entropy(net(x[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    return net.eval(), images, actions


def fit_xgb_head(net, images, actions, path: Path, rounds: int = 20, max_depth: int = 3) -> Path:
    """Fit an XGBoost head on the net's embeddings and save it where edge-export looks (head.xgb.json)."""
    import torch
    import xgboost as xgb

    with torch.no_grad():
        emb = net.embed(torch.from_numpy(images[:, None].astype(np.float32))).numpy()
    booster = xgb.train({"objective": "multi:softprob", "num_class": 4, "tree_method": "hist", "max_depth": max_depth,
                         "nthread": 2, "seed": 0}, xgb.DMatrix(emb, label=actions), rounds)
    booster.save_model(str(path))
    return path


def write_tiny_runs(
    root: Path, *, n: int = 512, epochs: int = 10, rounds: int = 20, max_depth: int = 3
) -> dict[str, Path]:
    """Two run folders sharing one trained net: ``mlp`` (policy.pt) and ``xgb`` (policy.pt + head.xgb.json)."""
    from edgebc.bc.checkpoint import XGB_HEAD, save_checkpoint
    from edgebc.runtime.imagespec import ImageSpec

    net, images, actions = train_tiny(n=n, epochs=epochs)
    save_checkpoint(
        root / "mlp" / "policy.pt",
        net,
        ImageSpec(),
        train={"source": "tests.tinymodels", "frames": n, "epochs": epochs},
    )
    (root / "xgb").mkdir(parents=True)
    fit_xgb_head(net, images, actions, root / "xgb" / XGB_HEAD, rounds=rounds, max_depth=max_depth)
    save_checkpoint(root / "xgb" / "policy.pt", net, ImageSpec(), head="xgboost")
    return {"mlp": root / "mlp", "xgb": root / "xgb"}
