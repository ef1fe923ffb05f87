"""The self-describing checkpoint (``policy.pt``): weights plus everything needed to rebuild and run them.

edge-export reads only this file (and ``head.xgb.json`` beside it for an XGBoost head).
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import torch

from edgebc.runtime import versioned
from edgebc.runtime.actions import ACTIONS
from edgebc.runtime.atomic import atomic_write_bytes
from edgebc.runtime.errors import EdgeBCError
from edgebc.runtime.imagespec import ImageSpec, ImageSpecSchema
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


FIX = "re-train or re-copy it"


class ModelConfig(msgspec.Struct):
    backbone: str  # the rest are PolicyNet's keyword arguments, checked by PolicyNet itself


class CheckpointHeader(msgspec.Struct):
    """Everything in policy.pt but the weights, as a schema: the fields edge-export and edge-train rely on.
    Other fields (train config, metrics, data hash) are kept but not checked."""

    format: str
    format_version: int
    classes: list[str]
    model: ModelConfig
    image_spec: ImageSpecSchema
    head: str = "mlp"
    preprocessing: dict[str, Any] | None = None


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
    versioned.check_format(payload, path, format=FORMAT, versions=FORMAT_VERSION, error=CheckpointError, fix=FIX)
    meta = {k: v for k, v in payload.items() if k != "state_dict"}
    header = versioned.validate(meta, CheckpointHeader, path, error=CheckpointError, fix=FIX)
    if header.classes != list(ACTIONS):
        raise CheckpointError(f"{path}: classes {header.classes} differ from edgebc's action space {list(ACTIONS)}")
    weights = payload.get("state_dict")
    if not isinstance(weights, Mapping):
        raise CheckpointError(f"{path} holds no weights (state_dict missing or not a mapping); {FIX}")
    try:
        model = PolicyNet(**payload["model"])
    except (TypeError, ValueError, KeyError) as e:
        raise CheckpointError(
            f"{path}: the saved model config cannot be built ({type(e).__name__}: {e}); {FIX}"
        ) from None
    try:
        model.load_state_dict(weights)
    except (RuntimeError, TypeError, AttributeError) as e:
        raise CheckpointError(
            f"{path}: weights do not match the saved architecture ({str(e).splitlines()[0]})"
        ) from None
    model.eval()
    return Checkpoint(model=model, image_spec=header.image_spec.to_spec(), meta=meta, path=path)
