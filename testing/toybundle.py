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


def with_manifest_section(src: str | Path, dst: str | Path, key: str, section) -> Path:
    """A copy of the unsigned bundle ``src`` at ``dst`` whose manifest has ``section`` under ``key`` (a shipped
    safety filter or stop hold, well formed or not, for the readers' tests)."""
    import json
    import shutil

    dst = Path(dst)
    shutil.copytree(src, dst)
    m = json.loads((dst / "manifest.json").read_text())
    m[key] = section
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


def toy_weights(h: int = 64, w: int = 64) -> tuple[np.ndarray, np.ndarray]:
    wmat = np.zeros((h * w, len(ACTIONS)), dtype=np.float32)
    cols = np.tile(np.arange(w), h)
    wmat[:, 0] = ((cols >= w // 3) & (cols < 2 * w // 3)) * 1.0
    wmat[:, 1] = (cols < w // 3) * 1.0
    wmat[:, 2] = (cols >= 2 * w // 3) * 1.0
    wmat /= 255.0 * 20.0
    bias = np.array([0.1, 0.0, 0.0, 0.0], dtype=np.float32)
    return wmat, bias


def write_toy_bundle(out: str | Path, h: int = 64, w: int = 64, *, constant: str | None = None,
                     margin: float = 10.0) -> Path:
    """The toy bundle; with ``constant`` (an action name) one that gives that action whatever it sees: a policy
    that drives into walls, for the safety filter's tests and measurements. ``margin``: that action's logit above
    the others' (10: p = 0.9999; 2: p = 0.71, an unsure policy)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    wmat, bias = toy_weights(h, w)
    if constant is not None:
        wmat, bias = np.zeros_like(wmat), np.eye(len(ACTIONS), dtype=np.float32)[ACTIONS.index(constant)] * margin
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
        "format": FORMAT, "format_version": FORMAT_VERSION, "name": f"always-{constant}" if constant else "toy",
        "kind": "onnx", "precision": "fp32",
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


def write_toy_int8_bundle(out: str | Path, calib_frames: int = 64) -> Path:
    """The toy graph statically quantised to int8 (QDQ) by export's quantiser: a real int8 bundle without torch."""
    from edgebc.export.quantize import quantize_int8
    from edgebc.testing.synthpaths import make_arrays

    out = write_toy_bundle(out)
    (out / "model.onnx").rename(out / "fp32.onnx")
    quant = quantize_int8(out / "fp32.onnx", out / "model.onnx", make_arrays(calib_frames, seed=5)[0])
    (out / "fp32.onnx").unlink()
    m = _manifest(out)
    m |= {"name": "toy-int8", "precision": "int8", "quantization": quant,
          "artifacts": [artifact_entry(out, "model.onnx", "policy", "onnx", precision="int8")]}
    atomic_write_json(out / "manifest.json", m)
    return out


def write_toy_hybrid_bundle(out: str | Path, *, compile_lib: bool = True, rounds: int = 10) -> Path:
    """A hybrid bundle without torch: a 3-feature ONNX backbone (path mass left/centre/right), XGBoost trees on
    it, their Treelite checkpoint and (``compile_lib``) the TL2cgen-compiled library, as edge-export lays them out."""
    import onnx
    import xgboost as xgb
    from onnx import TensorProto, helper, numpy_helper

    from edgebc.export import trees
    from edgebc.testing.synthpaths import make_arrays

    out = write_toy_bundle(out)
    (out / "model.onnx").unlink()
    wmat = toy_weights()[0][:, :3] * 20.0  # left/centre/right column masses, 0..~1
    graph = helper.make_graph(
        [helper.make_node("Flatten", ["image"], ["flat"], axis=1),
         helper.make_node("MatMul", ["flat", "W"], ["embedding"])],
        "toy-backbone",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 1, 64, 64])],
        [helper.make_tensor_value_info("embedding", TensorProto.FLOAT, ["N", 3])],
        initializer=[numpy_helper.from_array(wmat.astype(np.float32), "W")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, out / "backbone.onnx")
    images, actions = make_arrays(400, seed=11)
    emb = images.reshape(len(images), -1).astype(np.float32) @ wmat
    booster = xgb.train({"objective": "multi:softprob", "num_class": 4, "max_depth": 3, "nthread": 1, "seed": 0},
                        xgb.DMatrix(emb, label=actions), rounds)
    booster.save_model(str(out / "head.xgb.json"))
    tmodel = trees.convert_xgboost(out / "head.xgb.json", out / "head.treelite")
    arts = [artifact_entry(out, "backbone.onnx", "backbone", "onnx", precision="fp32"),
            artifact_entry(out, "head.treelite", "tree_head", "treelite")]
    if compile_lib:
        extra = trees.compile_lib(tmodel, out / "head.so")
        arts.append(artifact_entry(out, "head.so", "tree_head_lib", "tl2cgen", **extra))
    arts.append(artifact_entry(out, "head.xgb.json", "reference", "xgboost-json"))
    m = _manifest(out)
    m |= {"name": "toy-hybrid", "kind": "hybrid", "artifacts": arts,
          "backbone_output": {"name": "embedding", "shape": [None, 3], "meaning": "path mass left/centre/right"},
          "tree_head": {"num_tree": int(tmodel.num_tree), "num_feature": 3, "engines": ["tl2cgen", "gtil"],
                        "compiled": compile_lib}}
    atomic_write_json(out / "manifest.json", m)
    return out


def _manifest(out: Path) -> dict:
    import json

    return json.loads((out / "manifest.json").read_text())


def sign_toy_bundle(bundle: str | Path, key_dir: str | Path) -> Path:
    """Sign ``bundle``'s manifest with a key pair made in ``key_dir`` (as edge-export --sign does); returns the
    public key file a device would trust."""
    import json

    from edgebc.runtime import signing
    from edgebc.runtime.atomic import atomic_write_bytes

    priv, pub = signing.generate_keypair(key_dir)
    key = signing.load_private_key(priv)
    bundle = Path(bundle)
    m = json.loads((bundle / "manifest.json").read_text()) | {"signer": signing.signer_entry(key)}
    atomic_write_json(bundle / "manifest.json", m)
    atomic_write_bytes(bundle / signing.SIGNATURE, signing.sign((bundle / "manifest.json").read_bytes(), key))
    return pub
