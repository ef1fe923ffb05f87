"""torch -> ONNX: export with a dynamic batch axis, check, and optimise offline into the shipped graph."""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

INPUT_NAME = "image"
MIN_OPSET = 17


def export_onnx(module, shape: tuple[int, int], path: Path, *, output_name: str, opset: int = MIN_OPSET) -> Path:
    """Export ``module`` (eval mode, float32 N x 1 x H x W raw pixels in) to ``path`` and run ``onnx.checker``.

    The TorchScript-based exporter (``dynamo=False``) is used: the torch.export-based one needs
    onnxscript, which the export extra does not install, and gains nothing for these Conv/Linear nets.
    """
    import onnx
    import torch

    if opset < MIN_OPSET:
        from .errors import ExportError

        raise ExportError(f"--opset {opset} is too old: edgebc bundles need opset >= {MIN_OPSET}")
    example = torch.zeros(1, 1, *shape, dtype=torch.float32)
    # nn.MultiheadAttention's inference fast path (_native_multi_head_attention, used by ViTs in eval
    # mode) has no ONNX symbolic; the plain path exports as MatMul/Softmax and computes the same thing.
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.filterwarnings("ignore", category=DeprecationWarning)  # "legacy TorchScript-based exporter"
            # The input size is fixed by the image spec, so shape-dependent Python branches trace correctly.
            warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
            torch.onnx.export(
                module.eval(),
                (example,),
                str(path),
                input_names=[INPUT_NAME],
                output_names=[output_name],
                dynamic_axes={INPUT_NAME: {0: "N"}, output_name: {0: "N"}},
                opset_version=opset,
                do_constant_folding=True,
                dynamo=False,
            )
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    onnx.checker.check_model(str(path), full_check=True)
    return path


def optimise_onnx(src: Path, dst: Path) -> Path:
    """Save onnxruntime's offline-optimised graph (constant folding, BN folded into Conv, redundant nodes removed).

    Only the BASIC level is baked in: its rewrites are plain ONNX and portable; the hardware-specific
    fusions of the higher levels are applied at load time by the runtime on the device itself.
    """
    import onnx
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    so.optimized_model_filepath = str(dst)
    ort.InferenceSession(str(src), sess_options=so, providers=["CPUExecutionProvider"])
    onnx.checker.check_model(str(dst))
    return dst


def run_onnx(path: Path, images: np.ndarray, batch: int = 64, threads: int | None = None) -> np.ndarray:
    """Run a graph over N x H x W uint8 images in batches (for parity and calibration checks)."""
    from edgebc.runtime.onnx_backend import make_session

    sess = make_session(path, threads)
    name = sess.get_inputs()[0].name
    out = [
        sess.run(None, {name: images[i : i + batch, None].astype(np.float32)})[0] for i in range(0, len(images), batch)
    ]
    return np.concatenate(out)


def graph_facts(path: Path) -> dict:
    """Opset and operator counts of a saved graph, for the manifest."""
    import collections

    import onnx

    m = onnx.load(str(path), load_external_data=False)
    ops = collections.Counter(n.op_type for n in m.graph.node)
    return {
        "opset": next((o.version for o in m.opset_import if o.domain in ("", "ai.onnx")), None),
        "nodes": sum(ops.values()),
        "ops": dict(sorted(ops.items())),
    }
