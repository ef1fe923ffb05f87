"""Bring your own model: an ONNX classifier, a torch module + state dict, or external XGBoost trees -> a bundle.

The bundle's input is what every edgebc bundle reads, N x 1 x H x W raw gray pixels (0..255); the
model's own input (size, channels, pixel scaling) is described by an ``InputSpec`` and folded into the
graph in front of the model, and a ``ClassMap`` maps its N outputs onto forward/left/right/stop after
it (with a softmax when the outputs are logits). Parity compares the bundle with the user's own model
run on the same frames with the same preprocessing done in numpy (onnxruntime for ``--onnx``, torch
for ``--torch``, XGBoost on the backbone's embeddings for ``--xgboost``); int8 calibration and the
manifest are those of native checkpoints.
"""

from __future__ import annotations

from .cli import add_arguments, export_from_args, wants
from .exports import export_onnx_model, export_torch_model, export_xgboost_hybrid
from .graph import load_torch_module
from .spec import ClassMap, InputSpec
from .xgbcompat import xgboost_json_for_treelite

__all__ = [
    "add_arguments",
    "export_from_args",
    "wants",
    "export_onnx_model",
    "export_torch_model",
    "export_xgboost_hybrid",
    "load_torch_module",
    "ClassMap",
    "InputSpec",
    "xgboost_json_for_treelite",
]
