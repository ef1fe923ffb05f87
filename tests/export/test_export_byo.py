"""Bring your own model: an ONNX classifier, the reference paper's PolicyNet state dict, external XGBoost trees.

Each round-trips into a bundle that decides like the model it came from, with parity recorded in the manifest.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from edgebc.export.cli import main
from edgebc.runtime import load
from edgebc.runtime.manifest import read_manifest
from edgebc.testing.synthpaths import make_arrays
from edgebc.testing.toybundle import toy_weights


def _toy_classifier(path, *, logits=True):
    """A 5-output ONNX classifier on N x 1 x 64 x 64 pixels / 255: outputs are right, junk, forward, left, stop."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    w, b = toy_weights()
    w = w * 255.0 * 20.0 * 8.0  # the toy weights read raw pixels / 255 / 20; this model reads x / 255
    cols = np.stack([w[:, 2], np.zeros(len(w)), w[:, 0], w[:, 1], w[:, 3]], 1).astype(np.float32)
    bias = np.array([0, -5, 0.5, 0, 0], np.float32)
    nodes = [helper.make_node("Flatten", ["x"], ["f"], axis=1), helper.make_node("MatMul", ["f", "W"], ["m"]),
             helper.make_node("Add", ["m", "b"], ["y" if logits else "l"])]
    if not logits:
        nodes.append(helper.make_node("Softmax", ["l"], ["y"], axis=1))
    g = helper.make_graph(nodes, "toy5", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, 64, 64])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 5])],
                          initializer=[numpy_helper.from_array(cols, "W"), numpy_helper.from_array(bias, "b")])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, path)
    return cols, bias


def test_onnx_classifier_with_a_class_mapping_round_trips_in_int8(tmp_path):
    from edgebc.testing.synthpaths import write_dataset

    cols, bias = _toy_classifier(tmp_path / "m.onnx")
    calib = write_dataset(tmp_path / "calib", n=64, episodes=2, seed=4)
    out = tmp_path / "b"
    # The gate is set to the int8 tolerance this test asserts below (95 %): at the default 99 % one of the 64
    # calibration frames decides, and whether it flips depends on the installed numerics (a fresh install on
    # 2026-12-21, onnxruntime 1.32.0, onnx 1.24.0, numpy 2.4.6, got 63 of 64; earlier installs 64). What is under
    # test is the class mapping and the folding.
    assert main(["--onnx", str(tmp_path / "m.onnx"), "--classes", "right,-,fwd,left,stop", "--input-spec",
                 "64x64,view=bev,scale=unit", "--int8", "--calib", str(calib), "--out", str(out),
                 "--min-agreement", "0.95"]) == 0
    m = read_manifest(out)
    assert (m["kind"], m["precision"], m["image_spec"]["view"]) == ("onnx", "int8", "bev")
    assert m["model"]["class_index"] == [2, 3, 0, 4] and m["model"]["outputs"] == "logits"
    assert m["preprocessing"]["inside_graph"] and "x / 255" in m["preprocessing"]["steps"]
    assert m["parity"]["passed"] and {"onnx_fp32", "onnx_int8", "bundle"} <= set(m["parity"]["checks"])
    images, _ = make_arrays(60, seed=21)  # frames the export never saw
    z = images.reshape(60, -1).astype(np.float64) / 255 @ cols + bias
    e = np.exp(z[:, [2, 3, 0, 4]] - z[:, [2, 3, 0, 4]].max(1, keepdims=True))
    ref = e / e.sum(1, keepdims=True)
    got = load(out).predict_proba(images)
    assert (got.argmax(1) == ref.argmax(1)).mean() >= 0.95  # int8
    fp32 = load_fp32(out)(images)
    np.testing.assert_allclose(fp32, ref, atol=1e-5)  # the folded graph is exactly the model + mapping + softmax


def load_fp32(bundle):
    from edgebc.export.onnx_export import run_onnx

    return lambda x: run_onnx(bundle / "policy.fp32.onnx", x)


def test_onnx_model_with_unmapped_outputs_is_one_line_exit_2(tmp_path, capsys):
    _toy_classifier(tmp_path / "m.onnx", logits=False)
    for argv, msg in ((["--input-spec", "64x64"], "the model has 5 outputs: pass --classes"),
                      (["--input-spec", "32x32"], "--input-spec says N x 1 x 32 x 32"),
                      (["--classes", "fwd,left,right,stop,stop", "--input-spec", "64x64"], "two outputs onto stop"),
                      ([], "--input-spec is required")):
        assert main(["--onnx", str(tmp_path / "m.onnx"), *argv, "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("edge-export: error:") and msg in err and "\n" not in err
    assert not (tmp_path / "o").exists()


def test_reference_policynet_state_dict_exports_and_matches_torch(tmp_path):
    import torch

    from edgebc.bc.reference import policynet_mobilenet_v3

    torch.manual_seed(0)
    net = policynet_mobilenet_v3()
    torch.save(net.state_dict(), tmp_path / "policy.pth")  # exactly how the paper saves it
    out = tmp_path / "b"
    # Small frames keep this a few seconds on CPU; the adaptive pooling makes the net size-agnostic.
    assert main(["--torch", "edgebc.bc.reference:policynet_mobilenet_v3", "--weights", str(tmp_path / "policy.pth"),
                 "--input-spec", "64x64,scale=imagenet", "--parity-size", "8", "--out", str(out)]) == 0
    m = read_manifest(out)
    assert m["model"]["source"] == "torch" and m["parity"]["checks"]["bundle"]["agreement"] == 1.0
    images, _ = make_arrays(6, seed=3)
    x = np.repeat(images[:, None].astype(np.float32) / 255, 3, axis=1)
    x = (x - np.float32([0.485, 0.456, 0.406]).reshape(1, 3, 1, 1)) / np.float32([0.229, 0.224, 0.225]).reshape(
        1, 3, 1, 1)
    with torch.no_grad():
        ref = torch.softmax(net.eval()(torch.from_numpy(x)), 1).numpy()
    np.testing.assert_allclose(load(out).predict_proba(images), ref, atol=1e-4)


def test_paper_state_dict_names_load_and_a_wrong_one_is_refused(tmp_path, capsys):
    import torch

    from edgebc.bc.reference import policynet_mobilenet_v3, policynet_resnet50
    from edgebc.export.byo import load_torch_module

    state = policynet_resnet50().state_dict()
    assert {"backbone.0.weight", "backbone.4.0.conv1.weight", "policy.0.weight", "policy.2.bias"} <= set(state)
    assert state["policy.0.weight"].shape == (512, 2048)  # Linear(2048, 512), Linear(512, 4) as in the paper
    torch.save(state, tmp_path / "r50.pth")
    assert load_torch_module("edgebc.bc.reference:policynet_resnet50", tmp_path / "r50.pth").policy[2].out_features == 4
    torch.save(policynet_mobilenet_v3().state_dict(), tmp_path / "mnv3.pth")
    assert main(["--torch", "edgebc.bc.reference:policynet_resnet50", "--weights", str(tmp_path / "mnv3.pth"),
                 "--input-spec", "64x64,scale=imagenet", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "does not fit edgebc.bc.reference:policynet_resnet50" in err and "size mismatch for policy.0.weight" in err


def _xgb_on_toy_embeddings(tmp_path):
    """The toy hybrid bundle's backbone as a user's BACKBONE.onnx and its trees as the user's MODEL.json."""
    from edgebc.testing.toybundle import write_toy_hybrid_bundle

    src = write_toy_hybrid_bundle(tmp_path / "src", compile_lib=False)
    return src / "backbone.onnx", src / "head.xgb.json"


def test_external_xgboost_trees_make_a_compiled_hybrid_bundle(tmp_path):
    import xgboost as xgb

    backbone, model = _xgb_on_toy_embeddings(tmp_path)
    out = tmp_path / "b"
    assert main(["--xgboost", str(model), "--backbone-onnx", str(backbone), "--input-spec", "64x64,scale=raw",
                 "--out", str(out)]) == 0
    policy = load(out, allow_native=True)  # unsigned: the compiled library runs only when allowed
    assert policy.kind == "hybrid" and policy.backend.engine == "tl2cgen"
    assert read_manifest(out)["parity"]["checks"]["bundle"]["agreement"] == 1.0
    images, _ = make_arrays(50, seed=8)
    emb = images.reshape(50, -1).astype(np.float32) @ (toy_weights()[0][:, :3] * 20.0)
    ref = xgb.Booster(model_file=str(model)).predict(xgb.DMatrix(emb))
    np.testing.assert_allclose(policy.predict_proba(images), ref, atol=1e-5)


def _as_xgboost_3(src, dst, cats=None):
    """What xgboost >= 3.1 writes for the same model: a ``cats`` block and a per-class base_score vector."""
    d = json.loads(src.read_text())
    d["version"] = [3, 1, 0]
    d["learner"]["gradient_booster"]["model"]["cats"] = cats or {"enc": [], "feature_segments": [], "sorted_idx": []}
    lmp = d["learner"]["learner_model_param"]
    lmp["base_score"] = "[" + ",".join([lmp["base_score"]] * int(lmp["num_class"])) + "]"
    dst.write_text(json.dumps(d))
    return dst


def test_xgboost_3_json_loads_through_the_conversion_or_says_how(tmp_path, capsys):
    import treelite

    backbone, model = _xgb_on_toy_embeddings(tmp_path)
    new = _as_xgboost_3(model, tmp_path / "v3.json")
    with pytest.raises(treelite.TreeliteError):
        treelite.frontend.load_xgboost_model(str(new))  # what Treelite 4.1.2 does with it unaided
    common = ["--backbone-onnx", str(backbone), "--input-spec", "64x64,scale=raw", "--no-compile"]
    assert main(["--xgboost", str(new), *common, "--out", str(tmp_path / "b3")]) == 0
    images, _ = make_arrays(20, seed=9)
    np.testing.assert_allclose(load(tmp_path / "b3").predict_proba(images),
                               load(tmp_path / "src").predict_proba(images), atol=1e-6)
    cat = _as_xgboost_3(model, tmp_path / "cat.json", cats={"enc": [[0, 1]], "feature_segments": [0, 2],
                                                            "sorted_idx": [0, 1]})
    assert main(["--xgboost", str(cat), *common, "--out", str(tmp_path / "bc")]) == 2
    err = capsys.readouterr().err.strip()
    assert "categorical features" in err and "xgboost==2.1.4" in err and "\n" not in err


def test_paper_resnet50_embeddings_plus_xgboost_pipeline(tmp_path):
    """The paper's second pipeline: ImageNet ResNet-50 embeddings (a torchvision state dict) + an XGBoost classifier."""
    import torch
    import xgboost as xgb
    from torchvision import models

    from edgebc.bc.reference import resnet50_embeddings
    from edgebc.export.byo import InputSpec, load_torch_module

    torch.manual_seed(0)
    torch.save(models.resnet50(weights=None).state_dict(), tmp_path / "resnet50.pth")  # torchvision's names, fc too
    net = load_torch_module("edgebc.bc.reference:resnet50_embeddings", tmp_path / "resnet50.pth")
    assert isinstance(net, type(resnet50_embeddings()))
    spec = InputSpec.parse("32x32,scale=imagenet")
    images, actions = make_arrays(40, seed=2, size=32)
    with torch.no_grad():
        emb = net(torch.from_numpy(spec.apply(images))).numpy()
    assert emb.shape == (40, 2048)
    booster = xgb.train({"objective": "multi:softprob", "num_class": 4, "max_depth": 2, "nthread": 1},
                        xgb.DMatrix(emb, label=actions), 3)
    booster.save_model(str(tmp_path / "model.json"))
    out = tmp_path / "b"
    assert main(["--xgboost", str(tmp_path / "model.json"), "--torch", "edgebc.bc.reference:resnet50_embeddings",
                 "--weights", str(tmp_path / "resnet50.pth"), "--input-spec", "32x32,scale=imagenet",
                 "--parity-size", "8", "--out", str(out)]) == 0
    m = read_manifest(out)
    assert m["kind"] == "hybrid" and m["tree_head"]["num_feature"] == 2048 and m["parity"]["passed"]
    np.testing.assert_allclose(load(out).predict_proba(images[:5]), booster.predict(xgb.DMatrix(emb[:5])), atol=1e-4)
