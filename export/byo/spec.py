"""What a user's model reads and outputs: ``InputSpec`` (size, view, scaling, channels) and ``ClassMap``."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from edgebc.runtime.actions import ACTIONS, action_id
from edgebc.runtime.imagespec import VIEWS, ImageSpec

from .. import onnx_export
from ..errors import ExportError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
SCALES = ("raw", "unit", "imagenet")
INPUT = onnx_export.INPUT_NAME


@dataclass(frozen=True)
class InputSpec:
    """What the model reads: ``HxW``, the path-image view, pixel scaling and channels (gray copied to RGB)."""

    height: int
    width: int
    view: str = "camera"
    scale: str = "unit"  # raw: 0..255 | unit: x/255 | imagenet: x/255, RGB, (x - mean) / std
    channels: int = 1

    @classmethod
    def parse(cls, text: str) -> "InputSpec":
        """``"224x224,view=bev,scale=imagenet"`` (``channels`` defaults to 3 for imagenet, else 1)."""
        parts = [p.strip() for p in str(text).split(",") if p.strip()]
        try:
            h, w = (int(v) for v in parts[0].lower().split("x"))
            kv = dict(p.split("=", 1) for p in parts[1:])
        except (ValueError, IndexError):
            raise ExportError(
                f"--input-spec {text!r}: expected HxW[,view=camera|bev][,scale=raw|unit|imagenet][,channels=1|3]"
            ) from None
        unknown = set(kv) - {"view", "scale", "channels"}
        if unknown:
            raise ExportError(f"--input-spec {text!r}: unknown key(s) {', '.join(sorted(unknown))}")
        scale = kv.get("scale", "unit")
        if scale not in SCALES:
            raise ExportError(f"--input-spec: scale {scale!r} is not one of {', '.join(SCALES)}")
        if kv.get("view", "camera") not in VIEWS:
            raise ExportError(f"--input-spec: view {kv['view']!r} is not one of {', '.join(VIEWS)}")
        channels = int(kv.get("channels", 3 if scale == "imagenet" else 1))
        if channels not in (1, 3) or (scale == "imagenet" and channels != 3):
            raise ExportError("--input-spec: channels must be 1 or 3 (3 for scale=imagenet)")
        if not (8 <= h <= 1024 and 8 <= w <= 1024):
            raise ExportError(f"--input-spec: {h}x{w} is outside 8..1024 pixels a side")
        return cls(h, w, kv.get("view", "camera"), scale, channels)

    @property
    def image_shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    def image_spec(self) -> ImageSpec:
        return ImageSpec(self.height, self.width, self.view)

    def apply(self, images: np.ndarray) -> np.ndarray:
        """N x H x W uint8 -> the model's N x C x H x W float32 input (the numpy reference of the folded graph)."""
        x = images[:, None].astype(np.float32)
        if self.scale != "raw":
            x = x * np.float32(1 / 255)
        if self.channels == 3:
            x = np.repeat(x, 3, axis=1)
        if self.scale == "imagenet":
            x = (x - np.float32(IMAGENET_MEAN).reshape(1, 3, 1, 1)) / np.float32(IMAGENET_STD).reshape(1, 3, 1, 1)
        return np.ascontiguousarray(x, dtype=np.float32)

    def describe(self) -> dict:
        steps = [f"raw gray {self.height}x{self.width} uint8 as float32"]
        if self.scale != "raw":
            steps.append("x / 255")
        if self.channels == 3:
            steps.append("gray copied to 3 channels (RGB)")
        if self.scale == "imagenet":
            steps.append(f"(x - {list(IMAGENET_MEAN)}) / {list(IMAGENET_STD)} per channel")
        return {"inside_graph": True, "input_spec": asdict(self), "steps": steps}

    def nodes(self, out: str):
        """ONNX nodes + initializers turning ``image`` (N x 1 x H x W raw) into ``out`` (the model's input)."""
        from onnx import helper, numpy_helper

        nodes, inits, cur = [], [], INPUT
        if self.scale != "raw":
            inits.append(numpy_helper.from_array(np.array(1 / 255, np.float32), "pre/inv255"))
            nodes.append(helper.make_node("Mul", [cur, "pre/inv255"], ["pre/unit"]))
            cur = "pre/unit"
        if self.channels == 3:
            nodes.append(helper.make_node("Concat", [cur, cur, cur], ["pre/rgb"], axis=1))
            cur = "pre/rgb"
        if self.scale == "imagenet":
            inits += [
                numpy_helper.from_array(np.float32(IMAGENET_MEAN).reshape(1, 3, 1, 1), "pre/mean"),
                numpy_helper.from_array(np.float32(IMAGENET_STD).reshape(1, 3, 1, 1), "pre/std"),
            ]
            nodes += [
                helper.make_node("Sub", [cur, "pre/mean"], ["pre/centred"]),
                helper.make_node("Div", ["pre/centred", "pre/std"], ["pre/normed"]),
            ]
            cur = "pre/normed"
        nodes.append(helper.make_node("Identity", [cur], [out]))
        return nodes, inits


@dataclass(frozen=True)
class ClassMap:
    """Which model output is which action: ``index[a]`` is the output for ``ACTIONS[a]``; others are dropped."""

    index: tuple[int, ...]
    num_outputs: int

    @classmethod
    def parse(cls, text: str | None, num_outputs: int) -> "ClassMap":
        """``None`` (4 outputs in edgebc's order), or one name per output: an action name/alias, or ``-`` to drop it."""
        if text is None:
            if num_outputs != len(ACTIONS):
                raise ExportError(
                    f"the model has {num_outputs} outputs: pass --classes with one action name (or -) per output, "
                    "e.g. --classes fwd,left,right,stop,-"
                )
            return cls(tuple(range(len(ACTIONS))), num_outputs)
        names = [s.strip() for s in text.split(",")]
        if len(names) != num_outputs:
            raise ExportError(f"--classes names {len(names)} outputs, the model has {num_outputs}")
        index = {}
        for i, n in enumerate(names):
            if n == "-":
                continue
            try:
                a = action_id(n)
            except ValueError as e:
                raise ExportError(f"--classes: {e}") from None
            if a in index:
                raise ExportError(f"--classes maps two outputs onto {ACTIONS[a]}")
            index[a] = i
        missing = [ACTIONS[a] for a in range(len(ACTIONS)) if a not in index]
        if missing:
            raise ExportError(f"--classes maps no output onto {', '.join(missing)}")
        return cls(tuple(index[a] for a in range(len(ACTIONS))), num_outputs)

    def probs(self, outputs: np.ndarray, logits: bool) -> np.ndarray:
        """The numpy reference of the folded mapping: N x K outputs -> N x 4 probabilities."""
        x = np.asarray(outputs, np.float64)[:, list(self.index)]
        if logits:
            e = np.exp(x - x.max(1, keepdims=True))
            return (e / e.sum(1, keepdims=True)).astype(np.float32)
        return (x / x.sum(1, keepdims=True)).astype(np.float32)

    def nodes(self, src: str, logits: bool):
        from onnx import helper, numpy_helper

        inits = [numpy_helper.from_array(np.array(self.index, np.int64), "post/index")]
        nodes = [helper.make_node("Gather", [src, "post/index"], ["post/picked"], axis=1)]
        if logits:
            nodes.append(helper.make_node("Softmax", ["post/picked"], ["probs"], axis=1))
        else:  # probabilities of a subset: renormalise (MatMul by ones is a sum that needs no opset-specific axes)
            inits.append(numpy_helper.from_array(np.ones((len(ACTIONS), 1), np.float32), "post/ones"))
            nodes += [
                helper.make_node("MatMul", ["post/picked", "post/ones"], ["post/sum"]),
                helper.make_node("Div", ["post/picked", "post/sum"], ["probs"]),
            ]
        return nodes, inits
