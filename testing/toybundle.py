"""A torch-free toy bundle built straight from ONNX operators, for tests of the runtime, profiler and server.

The graph reads a 64x64 path image and scores each action from where the white pixels are:
mass in the left third -> left, right third -> right, mid-grey (stop marker) -> stop, else forward.
It is a real ONNX model loaded through the real runtime, just not a trained one.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from edgebc.runtime.actions import ACTIONS
from edgebc.runtime.atomic import atomic_write_json
from edgebc.runtime.imagespec import ImageSpec
from edgebc.runtime.manifest import FORMAT, FORMAT_VERSION, artifact_entry


def toy_weights(h: int = 64, w: int = 64) -> tuple[np.ndarray, np.ndarray]:
    wmat = np.zeros((h * w, len(ACTIONS)), dtype=np.float32)
    cols = np.tile(np.arange(w), h)
    wmat[:, 0] = ((cols >= w // 3) & (cols < 2 * w // 3)) * 1.0
    wmat[:, 1] = (cols < w // 3) * 1.0
    wmat[:, 2] = (cols >= 2 * w // 3) * 1.0
    wmat /= 255.0 * 20.0
    bias = np.array([0.1, 0.0, 0.0, 0.0], dtype=np.float32)
    return wmat, bias


def write_toy_bundle(out: str | Path, h: int = 64, w: int = 64) -> Path:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    wmat, bias = toy_weights(h, w)
    graph = helper.make_graph(
        [helper.make_node("Flatten", ["image"], ["flat"], axis=1),
         helper.make_node("MatMul", ["flat", "W"], ["mm"]),
         helper.make_node("Add", ["mm", "b"], ["logits"]),
         helper.make_node("Softmax", ["logits"], ["probs"], axis=1)],
        "toy",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 1, h, w])],
        [helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["N", len(ACTIONS)])],
        initializer=[numpy_helper.from_array(wmat, "W"), numpy_helper.from_array(bias, "b")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, out / "model.onnx")
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "name": "toy", "kind": "onnx", "precision": "fp32",
        "classes": list(ACTIONS), "image_spec": ImageSpec(h, w).to_dict(),
        "input": {"name": "image", "shape": [None, 1, h, w], "dtype": "float32", "layout": "NCHW",
                  "encoding": "raw grayscale pixel values 0..255"},
        "output": {"name": "probs", "shape": [None, len(ACTIONS)], "meaning": "softmax probabilities in classes order"},
        "preprocessing": {"inside_graph": True, "steps": ["x / 255 / 20 (folded into the weights)"]},
        "artifacts": [artifact_entry(out, "model.onnx", "policy", "onnx", precision="fp32")],
        "parity": {}, "tools": {"onnx": onnx.__version__}, "source": {"toy": True},
    }
    atomic_write_json(out / "manifest.json", manifest)
    return out
