"""Export round trips: every bundle kind made from a tiny trained edgecnn loads, decides like the checkpoint,
and records honest parity figures."""
from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from edgebc.bc.checkpoint import load_checkpoint
from edgebc.runtime import load
from edgebc.runtime.dataset import load_dataset
from edgebc.runtime.manifest import read_manifest, sha256_file
from edgebc.testing.synthpaths import make_arrays

KINDS = {
    "fp32": ("onnx", "fp32"),
    "int8": ("onnx", "int8"),
    "hybrid": ("hybrid", "fp32"),
    "hybrid_gtil": ("hybrid", "fp32"),
}


def _torch_probs(run, images):
    ck = load_checkpoint(run)
    with torch.no_grad():
        x = torch.from_numpy(images[:, None].astype(np.float32))
        if ck.head == "mlp":
            return torch.softmax(ck.model(x), 1).numpy()
        import xgboost as xgb

        return xgb.Booster(model_file=str(ck.xgb_path)).predict(xgb.DMatrix(ck.model.embed(x).numpy()))


@pytest.mark.parametrize("name", list(KINDS))
def test_each_kind_round_trips_and_decides_like_the_checkpoint(bundles, tiny_runs, name):
    policy = load(bundles[name], threads=1)
    kind, precision = KINDS[name]
    assert (policy.kind, policy.precision) == (kind, precision)
    images, _ = make_arrays(120, seed=7)  # frames the export never saw
    run = tiny_runs["xgb" if kind == "hybrid" else "mlp"]
    ref = _torch_probs(run, images)
    got = policy.predict_proba(images)
    assert got.shape == (120, 4) and np.allclose(got.sum(1), 1, atol=1e-4)
    assert (got.argmax(1) == ref.argmax(1)).mean() >= 0.98
    d = policy.act(images[0])
    assert d.action_id == int(got[0].argmax()) and d.latency_ms > 0


def test_manifest_says_exactly_what_the_bundle_is(bundles, tiny_runs):
    m = read_manifest(bundles["int8"])
    assert m["input"]["shape"] == [None, 1, 64, 64] and m["input"]["dtype"] == "float32"
    assert m["preprocessing"]["inside_graph"] is True
    roles = {a["path"]: (a["role"], a.get("precision")) for a in m["artifacts"]}
    assert roles == {
        "policy.onnx": ("policy", "int8"),
        "policy.fp32.onnx": ("reference", "fp32"),
        "parity.npz": ("reference", None),
    }
    # The parity frames a GPU provider is checked on: the bundle's own CPU outputs on held-out frames.
    with np.load(bundles["int8"] / "parity.npz") as z:
        assert z["images"].shape == (64, 64, 64) and z["images"].dtype == np.uint8
        np.testing.assert_allclose(z["probs"], load(bundles["int8"]).predict_proba(z["images"]), atol=1e-6)
    assert all(m["tools"][t] for t in ("torch", "onnx", "onnxruntime", "treelite", "tl2cgen", "xgboost"))
    assert m["source"]["sha256"] == sha256_file(tiny_runs["mlp"] / "policy.pt")
    assert m["source"]["train"]["source"] == "tests.tinymodels"  # the checkpoint's training config travels along
    assert m["quantization"]["calibration"] == {"method": "minmax", "frames": 200}
    # the graph really is QDQ int8, with a dynamic batch axis, opset >= 17
    g = onnx.load(str(bundles["int8"] / "policy.onnx"))
    assert any(n.op_type == "QuantizeLinear" for n in g.graph.node)
    assert g.graph.input[0].type.tensor_type.shape.dim[0].dim_param
    assert max(o.version for o in g.opset_import if o.domain in ("", "ai.onnx")) >= 17
    h = read_manifest(bundles["hybrid"])
    assert {a["role"] for a in h["artifacts"]} == {"backbone", "tree_head", "tree_head_lib", "reference"}
    lib = next(a for a in h["artifacts"] if a["role"] == "tree_head_lib")
    assert lib["system"] and lib["machine"] and lib["toolchain"] == "gcc"
    assert h["tree_head"]["num_feature"] == h["backbone_output"]["shape"][1]
    g = read_manifest(bundles["hybrid_gtil"])
    assert "tree_head_lib" not in {a["role"] for a in g["artifacts"]}
    assert g["tree_head"]["not_compiled_because"] == "--no-compile"


@pytest.mark.parametrize("name", ["fp32", "int8", "hybrid"])
def test_parity_figures_match_a_recomputation(bundles, tiny_runs, tiny_data, name):
    m = read_manifest(bundles[name])
    par = m["parity"]
    held = load_dataset(tiny_data["held"], progress=False)
    assert par["set"]["frames"] == len(held) and par["set"]["kind"] == "parity"
    ref = _torch_probs(tiny_runs["xgb" if m["kind"] == "hybrid" else "mlp"], held.images)
    got = load(bundles[name]).predict_proba(held.images)
    rec = par["checks"]["bundle"]
    assert rec["agreement"] == pytest.approx(float((ref.argmax(1) == got.argmax(1)).mean()))
    assert rec["max_abs_prob_diff"] == pytest.approx(float(np.abs(ref - got).max()), abs=1e-6)
    assert par["accuracy"]["bundle"] == pytest.approx(float((got.argmax(1) == held.actions).mean()))
    assert par["passed"] and par["min_agreement"] == 0.99


def test_int8_agrees_above_threshold_and_is_smaller(bundles):
    from edgebc.runtime.manifest import runtime_bytes

    m = read_manifest(bundles["int8"])
    assert runtime_bytes(m) == (bundles["int8"] / "policy.onnx").stat().st_size  # the fp32 reference is not counted
    par = m["parity"]
    assert par["checks"]["onnx_int8"]["agreement"] >= 0.99
    assert par["checks"]["onnx_fp32"]["max_abs_prob_diff"] < 1e-4
    assert (bundles["int8"] / "policy.onnx").stat().st_size < 0.6 * (
        bundles["int8"] / "policy.fp32.onnx"
    ).stat().st_size


def test_hybrid_compiled_and_gtil_heads_agree(bundles, signing_keys):
    so, gtil = load(bundles["hybrid"], trusted_keys=[signing_keys["public"]]), load(bundles["hybrid_gtil"])
    assert (so.backend.engine, gtil.backend.engine) == ("tl2cgen", "gtil")
    images, _ = make_arrays(64, seed=9)
    np.testing.assert_allclose(so.predict_proba(images), gtil.predict_proba(images), atol=1e-5)
    checks = read_manifest(bundles["hybrid"])["parity"]["checks"]
    assert checks["tl2cgen"]["agreement"] == 1.0 and checks["treelite_gtil"]["max_abs_prob_diff"] < 1e-5


def _rewrite(bundle, fn):
    p = bundle / "manifest.json"
    m = json.loads(p.read_text())
    fn(m)
    p.write_text(json.dumps(m))


def _lib(m):
    return next(a for a in m["artifacts"] if a["role"] == "tree_head_lib")


def test_library_for_another_platform_or_unloadable_falls_back_to_gtil(bundles, tmp_path):
    import shutil

    b = tmp_path / "b"
    shutil.copytree(bundles["hybrid"], b)
    (b / "manifest.sig").unlink()  # edited below, so unsigned: allow_native stands in for the trust
    here = _lib(read_manifest(bundles["hybrid"]))["machine"]
    _rewrite(b, lambda m: _lib(m).update(machine="riscv64") or m.pop("signer"))
    p = load(b, allow_native=True)
    assert p.backend.engine == "gtil" and "riscv64" in p.backend.engine_reason
    # a library that cannot be dlopen'ed here (hash made to match, so only loading can catch it)
    (b / "head.so").write_bytes(b"\x7fELF not really")
    _rewrite(
        b,
        lambda m: _lib(m).update(machine=here, sha256=sha256_file(b / "head.so"), bytes=(b / "head.so").stat().st_size),
    )
    p = load(b, allow_native=True)
    assert p.backend.engine == "gtil" and "cannot load head.so" in p.backend.engine_reason
    img = make_arrays(1, seed=3)[0][0]
    np.testing.assert_allclose(p.act(img).probs, load(bundles["hybrid"]).act(img).probs, atol=1e-5)


def test_parity_defaults_to_the_runs_test_split(tiny_runs, tiny_data, tmp_path):
    import shutil

    from edgebc.export import export_bundle

    run = tmp_path / "run"
    shutil.copytree(tiny_runs["mlp"], run)
    held = load_dataset(tiny_data["held"], progress=False)
    test_files = held.files[::3]
    # the layout edge-train writes: split.json with file names, metrics.json naming the dataset
    (run / "split.json").write_text(json.dumps({"kind": "route", "test": {"files": test_files}}))
    (run / "metrics.json").write_text(json.dumps({"dataset": str(tiny_data["held"])}))
    m = export_bundle(run, tmp_path / "b")
    assert m["parity"]["set"]["kind"] == "split" and m["parity"]["set"]["frames"] == len(test_files)
    assert "accuracy" in m["parity"]
    # without a split or any dataset, parity still runs, on drawn probe images, and says so
    (run / "split.json").unlink()
    m = export_bundle(run, tmp_path / "b")
    assert m["parity"]["set"]["kind"] == "probe" and not m["parity"]["set"]["labelled"]
    assert m["parity"]["checks"]["onnx_fp32"]["agreement"] == 1.0


def test_treelite_checkpoint_round_trips_without_version_warnings(bundles, tiny_runs, tmp_path):
    import warnings

    import tl2cgen
    import treelite
    import xgboost as xgb

    emb = np.random.default_rng(0).uniform(0, 3, (50, read_manifest(bundles["hybrid"])["tree_head"]["num_feature"]))
    emb = emb.astype(np.float32)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = treelite.Model.deserialize(str(bundles["hybrid"] / "head.treelite"))
        tl2cgen.export_lib(model, toolchain="gcc", libpath=str(tmp_path / "h.so"))
        lib = tl2cgen.Predictor(str(tmp_path / "h.so")).predict(tl2cgen.DMatrix(emb)).reshape(50, -1)
    assert not [w for w in caught if "version" in str(w.message).lower()]
    ref = xgb.Booster(model_file=str(tiny_runs["xgb"] / "head.xgb.json")).predict(xgb.DMatrix(emb))
    np.testing.assert_allclose(treelite.gtil.predict(model, emb).reshape(50, -1), ref, atol=1e-5)
    np.testing.assert_allclose(lib, ref, atol=1e-5)


def test_hybrid_honours_the_thread_count(bundles):
    for threads in (1, 2):
        be = load(bundles["hybrid"], threads=threads).backend
        assert be.session.get_session_options().intra_op_num_threads == threads and be.nthread == threads
