"""A TL2cgen-compiled tree library called through its C ABI with ctypes: no Python tree package on the device.

TL2cgen's generated ``main.c`` exports plain C functions: ``get_num_feature()``, ``get_num_target()``,
``get_num_class(int32_t* out)``, ``get_threshold_type()`` / ``get_leaf_output_type()`` ("float32" or
"float64") and ``predict(union Entry* row, int pred_margin, <leaf type>* result)``, which scores one
row, adding into a zeroed ``result`` of ``num_target x max(num_class)`` values and applying the
model's postprocessor (softmax for XGBoost's multi:softprob). ``union Entry`` is
``{int missing; <threshold type> fvalue; int qvalue;}``: a row is the feature values with
``missing == -1`` marking an absent one. This module decides *how* a library is run; *whether* a
bundle's library may be loaded at all is the caller's decision.
"""
from __future__ import annotations

import ctypes
import os
from pathlib import Path

import numpy as np

_TYPES = {"float32": (np.float32, np.int32), "float64": (np.float64, np.int64)}


class CompiledTrees:
    """``predict(x)``: N x num_feature features -> N x (num_target * max num_class) outputs, via ctypes."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        # An absolute path: a bare name would make dlopen search the library path instead of the bundle.
        lib = ctypes.CDLL(str(self.path.resolve()))  # OSError when it cannot be loaded here
        for name in ("get_num_feature", "get_num_target", "get_threshold_type", "get_leaf_output_type"):
            if not hasattr(lib, name):
                raise OSError(f"{self.path.name} is not a TL2cgen library (no {name})")
        lib.get_num_feature.restype = ctypes.c_int32
        lib.get_num_target.restype = ctypes.c_int32
        lib.get_threshold_type.restype = ctypes.c_char_p
        lib.get_leaf_output_type.restype = ctypes.c_char_p
        self.num_feature = int(lib.get_num_feature())
        self.num_target = int(lib.get_num_target())
        classes = (ctypes.c_int32 * self.num_target)()
        lib.get_num_class(classes)
        self.num_class = [int(c) for c in classes]
        self.threshold_type = lib.get_threshold_type().decode()
        self.leaf_output_type = lib.get_leaf_output_type().decode()
        if self.threshold_type not in _TYPES or self.leaf_output_type not in _TYPES:
            raise OSError(f"{self.path.name}: unsupported types {self.threshold_type}/{self.leaf_output_type}")
        self._value, self._missing_as = _TYPES[self.threshold_type]
        self._leaf = _TYPES[self.leaf_output_type][0]
        self.width = self.num_target * max(self.num_class)
        self._predict = lib.predict
        self._predict.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p]
        self._predict.restype = None
        self._lib = lib  # keep the library mapped while this object lives

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Probabilities (after the model's postprocessor), float32, one row per input row."""
        x = np.asarray(x)
        if x.ndim != 2 or x.shape[1] != self.num_feature:
            raise ValueError(f"{self.path.name} reads {self.num_feature} features, got shape {x.shape}")
        rows = np.array(x, dtype=self._value, order="C", copy=True)
        nan = np.isnan(rows)
        if nan.any():
            rows.view(self._missing_as)[nan] = -1  # the union's ``missing`` field: this feature is absent
        out = np.zeros((len(rows), self.width), dtype=self._leaf)
        step_in, step_out = rows.strides[0], out.strides[0]
        base_in, base_out = rows.ctypes.data, out.ctypes.data
        predict = self._predict
        for i in range(len(rows)):
            predict(base_in + i * step_in, 0, base_out + i * step_out)
        return out.astype(np.float32, copy=False)
