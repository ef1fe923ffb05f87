"""Static int8 quantisation with onnxruntime: quant_pre_process, then QDQ with per-channel weights.

Calibration reads a few hundred real path images through a ``CalibrationDataReader``.
"""
from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np

from .errors import ExportError

CALIB_METHODS = ("minmax", "entropy", "percentile")


class PathImageReader:
    """CalibrationDataReader over N x H x W uint8 images, fed as raw float32 pixels in small batches.

    Every batch has the same size: the last one is filled up from the first frames. onnxruntime's histogram
    calibrators (entropy, percentile) stack the batches' activations into one array and fail on a short last
    batch (300 frames, the default, are 18 batches of 16 and one of 12)."""

    def __init__(self, input_name: str, images: np.ndarray, batch: int = 16):
        self.input_name = input_name
        self.images = images
        self.batch = batch
        self.rewind()

    def rewind(self) -> None:
        self._i = 0

    def get_next(self) -> dict | None:
        if self._i >= len(self.images):
            return None
        idx = np.arange(self._i, self._i + min(self.batch, len(self.images))) % len(self.images)
        x = self.images[idx, None].astype(np.float32)
        self._i += self.batch
        return {self.input_name: x}


def _method(name: str):
    from onnxruntime.quantization import CalibrationMethod

    table = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
             "percentile": CalibrationMethod.Percentile}
    if name not in table:
        raise ExportError(f"unknown calibration method {name!r} (choose from {', '.join(CALIB_METHODS)})")
    return table[name]


def quantize_int8(
    src: Path, dst: Path, images: np.ndarray, *, method: str = "minmax", input_name: str = "image"
) -> dict:
    """Quantise the fp32 graph ``src`` into ``dst``; returns the settings for the manifest.

    Softmax stays in float: quantising the probabilities would only round them, the decision
    is made before it.
    """
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quant_pre_process,
        quantize_static,
    )

    calibrate_method = _method(method)
    if len(images) == 0:
        raise ExportError("the calibration set is empty")

    class Reader(PathImageReader, CalibrationDataReader):
        pass

    with tempfile.TemporaryDirectory(prefix="edgebc-quant-") as tmp:
        pre = Path(tmp) / "pre.onnx"
        # sympy is in the export extra, so the symbolic shape inference runs; it is what lets the
        # quantiser see every activation's shape.
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=False)
        softmax = [n.name for n in onnx.load(str(pre)).graph.node if n.op_type == "Softmax"]
        logging.getLogger().setLevel(max(logging.getLogger().level, logging.WARNING))
        quantize_static(
            str(pre),
            str(dst),
            Reader(input_name, images),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=calibrate_method,
            nodes_to_exclude=softmax,
        )
    onnx.checker.check_model(str(dst))
    return {
        "method": "static",
        "format": "QDQ",
        "per_channel": True,
        "activations": "int8",
        "weights": "int8",
        "calibration": {"method": method, "frames": int(len(images))},
        "kept_float": softmax,
    }
