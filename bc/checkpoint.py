"""The self-describing checkpoint (``policy.pt``): weights plus everything needed to rebuild and run them.

edge-export reads only this file (and ``head.xgb.json`` beside it for an XGBoost head).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

from edgebc.runtime.actions import ACTIONS
from edgebc.runtime.atomic import atomic_write_bytes
from edgebc.runtime.errors import EdgeBCError
from edgebc.runtime.imagespec import ImageSpec
from edgebc.runtime.outputs import OutputKind

from .model import PolicyNet

FORMAT = "edgebc.checkpoint"
FORMAT_VERSION = 1
XGB_HEAD = "head.xgb.json"


def _checkpoint_format(path: Path) -> object:
    """The format field of a policy.pt, read without building the model (weights memory-mapped, not loaded)."""
    import pickle

    try:
        payload = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError):
        return None
    return payload.get("format") if isinstance(payload, dict) else None


#: How ``edge-train --out`` recognises an earlier run folder it may replace.
RUN_OUTPUT = OutputKind("run", "policy.pt", FORMAT, read_format=_checkpoint_format)


class CheckpointError(EdgeBCError):
    """A checkpoint is missing, corrupt or of an unknown format."""


@dataclass
class Checkpoint:
    model: PolicyNet          # in eval mode
    image_spec: ImageSpec
    meta: dict                # everything saved except the weights
    path: Path

    @property
    def head(self) -> str:
        return self.meta.get("head", "mlp")

    @property
    def xgb_path(self) -> Path | None:
        """The XGBoost head beside the checkpoint, for ``head == 'xgboost'``."""
        return self.path.parent / XGB_HEAD if self.head == "xgboost" else None


def save_checkpoint(path: str | os.PathLike, model: PolicyNet, image_spec: ImageSpec, **meta) -> Path:
    """Write ``policy.pt`` atomically. ``meta`` carries e.g. head, train config, data hash, pretrained, metrics."""
    import io

    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "classes": list(ACTIONS),
               "model": model.config, "image_spec": image_spec.to_dict(),
               "preprocessing": model.pre.describe(), "head": "mlp", **meta,
               "state_dict": model.state_dict()}
    buf = io.BytesIO()
    torch.save(payload, buf)
    return atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike) -> Checkpoint:
    path = Path(path)
    if path.is_dir():
        path = path / "policy.pt"
    if not path.exists():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(
            f"{path} is not a readable edgebc checkpoint ({type(e).__name__}); re-train or re-copy it"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an edgebc checkpoint (no format {FORMAT!r})")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format_version {payload.get('format_version')} is not supported (expected "
            f"{FORMAT_VERSION})"
        )
    cfg = payload["model"]
    model = PolicyNet(**cfg)
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as e:
        raise CheckpointError(
            f"{path}: weights do not match the saved architecture ({str(e).splitlines()[0]})"
        ) from None
    model.eval()
    meta = {k: v for k, v in payload.items() if k != "state_dict"}
    return Checkpoint(model=model, image_spec=ImageSpec.from_dict(payload["image_spec"]), meta=meta, path=path)
