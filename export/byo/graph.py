"""Load a user's ONNX graph or torch module and fold the input spec and class map around it into one graph."""

from __future__ import annotations

import importlib
import warnings
from pathlib import Path

import numpy as np

from ..errors import ExportError
from .spec import INPUT, InputSpec


def load_onnx(path) -> "onnx.ModelProto":  # noqa: F821
    import onnx

    p = Path(path)
    if not p.is_file():
        raise ExportError(f"ONNX model not found: {p}")
    try:
        m = onnx.load(str(p))
        onnx.checker.check_model(m)
    except Exception as e:  # onnx raises DecodeError / ValidationError
        raise ExportError(f"{p}: not a valid ONNX model ({type(e).__name__}: {str(e).splitlines()[0][:160]})") from None
    return m


def check_input(m, spec: InputSpec, where) -> tuple[str, str]:
    """The model's (input name, first output name); its input must be N x C x H x W as the spec says."""
    inits = {i.name for i in m.graph.initializer}
    inputs = [i for i in m.graph.input if i.name not in inits]
    if len(inputs) != 1:
        raise ExportError(f"{where}: the model must have one image input, it has {len(inputs)}")
    dims = inputs[0].type.tensor_type.shape.dim
    want = [None, spec.channels, spec.height, spec.width]
    got = [d.dim_value if d.HasField("dim_value") else None for d in dims]
    if len(got) != 4 or any(g is not None and w is not None and g != w for g, w in zip(got, want)):
        raise ExportError(
            f"{where}: the model reads {got}, --input-spec says N x {spec.channels} x {spec.height} x {spec.width}"
        )
    if got[0] not in (None, 1):
        raise ExportError(f"{where}: the model's batch size is fixed at {got[0]}; export it with a dynamic batch axis")
    # A batch fixed at 1 is made symbolic so that parity, calibration and act_batch can send N frames.
    dims[0].Clear()
    dims[0].dim_param = "N"
    for o in m.graph.output:
        od = o.type.tensor_type.shape.dim
        if od and od[0].HasField("dim_value") and od[0].dim_value == 1:
            od[0].Clear()
            od[0].dim_param = "N"
    return inputs[0].name, m.graph.output[0].name


def opset_of(m) -> int:
    return next(o.version for o in m.opset_import if o.domain in ("", "ai.onnx"))


def wrap(m, spec: InputSpec, post, out_name: str):
    """``image`` -> preprocessing -> the model -> ``post`` nodes -> ``out_name``: one graph."""
    import onnx
    from onnx import TensorProto, compose, helper

    in_name, model_out = check_input(m, spec, "model")
    opset = max(opset_of(m), 13)
    if opset_of(m) < 13:
        m = onnx.version_converter.convert_version(m, 13)
    user = compose.add_prefix(m, "user/")
    pre_nodes, pre_inits = spec.nodes("pre/out")
    pre = helper.make_model(
        helper.make_graph(
            pre_nodes,
            "pre",
            [helper.make_tensor_value_info(INPUT, TensorProto.FLOAT, ["N", 1, spec.height, spec.width])],
            [helper.make_tensor_value_info("pre/out", TensorProto.FLOAT, ["N", spec.channels, *spec.image_shape])],
            initializer=pre_inits,
        ),
        opset_imports=list(user.opset_import),
        ir_version=user.ir_version,
    )
    merged = compose.merge_models(pre, user, io_map=[("pre/out", f"user/{in_name}")], outputs=[f"user/{model_out}"])
    post_nodes, post_inits = post("post/in")
    tail = helper.make_model(
        helper.make_graph(
            post_nodes,
            "post",
            [helper.make_tensor_value_info("post/in", TensorProto.FLOAT, ["N", None])],
            [helper.make_tensor_value_info(out_name, TensorProto.FLOAT, ["N", None])],
            initializer=post_inits,
        ),
        opset_imports=list(merged.opset_import),
        ir_version=merged.ir_version,
    )
    full = compose.merge_models(merged, tail, io_map=[(f"user/{model_out}", "post/in")], outputs=[out_name])
    # merge_models repeats the opsets of every part; the quantiser wants each domain once.
    used = {n.domain for n in full.graph.node} | {""}
    keep = list({o.domain: o for o in full.opset_import if o.domain in used}.values())
    del full.opset_import[:]
    full.opset_import.extend(keep)
    onnx.checker.check_model(full)
    return full, opset


def run_model(path_or_model, x: np.ndarray, batch: int = 32) -> np.ndarray:
    import onnxruntime as ort

    src = path_or_model if isinstance(path_or_model, (str, Path)) else path_or_model.SerializeToString()
    sess = ort.InferenceSession(str(src) if isinstance(src, Path) else src, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    return np.concatenate([sess.run(None, {name: x[i : i + batch]})[0] for i in range(0, len(x), batch)])


def outputs_are_logits(kind: str, outputs: np.ndarray) -> bool:
    if kind in ("logits", "probs"):
        return kind == "logits"
    o = np.asarray(outputs, np.float64)
    looks_like_probs = (o >= -1e-6).all() and np.allclose(o.sum(1), 1.0, atol=1e-3)
    return not looks_like_probs


def load_torch_module(target: str, weights) -> "torch.nn.Module":  # noqa: F821
    """``MODULE:CALLABLE`` -> the module it builds, with the state dict ``weights`` loaded (strictly), in eval mode."""
    import torch

    mod_name, _, attr = target.partition(":")
    if not mod_name or not attr:
        raise ExportError(f"--torch {target!r}: expected MODULE:CALLABLE, e.g. edgebc.bc.reference:policynet_resnet50")
    try:
        factory = getattr(importlib.import_module(mod_name), attr)
    except (ImportError, AttributeError) as e:
        raise ExportError(f"--torch {target!r}: {type(e).__name__}: {e}") from None
    module = factory()
    if not isinstance(module, torch.nn.Module):
        raise ExportError(f"--torch {target!r} returned a {type(module).__name__}, not a torch.nn.Module")
    if weights is not None:
        p = Path(weights)
        if not p.is_file():
            raise ExportError(f"--weights not found: {p}")
        try:
            state = torch.load(str(p), map_location="cpu", weights_only=True)
        except Exception as e:  # pickle/zip errors of a file that is not a state dict
            raise ExportError(f"{p}: not a torch state dict ({type(e).__name__})") from None
        if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
            state = state["state_dict"]
        if not isinstance(state, dict):
            raise ExportError(
                f"{p}: holds a {type(state).__name__}, expected a state dict (torch.save(model.state_dict()))"
            )
        adapt = getattr(importlib.import_module(mod_name), "adapt_state_dict", None)
        if adapt is not None:
            state = adapt(module, state)
        try:
            result = module.load_state_dict(state, strict=False)
        except RuntimeError as e:  # a parameter of the right name and the wrong shape
            detail = next((ln.strip() for ln in str(e).splitlines() if "size mismatch" in ln), str(e).splitlines()[0])
            raise ExportError(f"{p} does not fit {target}: {detail[:200]}") from None
        if result.missing_keys or result.unexpected_keys:
            raise ExportError(
                f"{p} does not fit {target}: {len(result.missing_keys)} missing "
                f"({', '.join(result.missing_keys[:3])}...), {len(result.unexpected_keys)} unexpected "
                f"({', '.join(result.unexpected_keys[:3])}...)"
            )
    return module.eval()


def torch_to_onnx(module, spec: InputSpec, path: Path, opset: int = 17):
    """Export the bare module (its own N x C x H x W input) to ONNX with a dynamic batch axis."""
    import onnx
    import torch

    example = torch.zeros(1, spec.channels, spec.height, spec.width)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        torch.onnx.export(
            module,
            (example,),
            str(path),
            input_names=["x"],
            output_names=["y"],
            dynamic_axes={"x": {0: "N"}, "y": {0: "N"}},
            opset_version=opset,
            do_constant_folding=True,
            dynamo=False,
        )
    return onnx.load(str(path))


def torch_reference(module, spec: InputSpec, batch: int = 16):
    import torch

    def run(x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return np.concatenate(
                [module(torch.from_numpy(spec.apply(x[i : i + batch]))).numpy() for i in range(0, len(x), batch)]
            )

    return run
