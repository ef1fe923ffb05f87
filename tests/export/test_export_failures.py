"""What goes wrong, and how edge-export and load() say so: failed parity, bad checkpoints, tampered bundles."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from edgebc.export import ExportError, export_bundle
from edgebc.export.cli import main
from edgebc.runtime import BundleError, InputError, load
from edgebc.runtime.dataset import DatasetWriter
from edgebc.testing.synthpaths import make_arrays


@pytest.fixture(scope="module")
def black_calib(tmp_path_factory):
    """A calibration set of empty frames: int8 ranges fitted to it cannot represent real path images."""
    out = tmp_path_factory.mktemp("black") / "calib"
    with DatasetWriter(out) as w:
        for i in range(16):
            w.add(np.zeros((64, 64), np.uint8), i % 4)
    return out


def test_failing_parity_exits_nonzero_and_leaves_nothing(tiny_runs, tiny_data, black_calib, tmp_path, capsys):
    out = tmp_path / "bundle"
    rc = main([str(tiny_runs["mlp"]), "--out", str(out), "--int8", "--calib", str(black_calib),
               "--parity", str(tiny_data["held"])])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "parity failed" in err and "onnx_int8" in err
    assert not out.exists() and list(tmp_path.iterdir()) == []
    # the same export with the gate lowered succeeds and records the poor agreement honestly
    m = export_bundle(tiny_runs["mlp"], out, int8=True, calib=black_calib, parity=tiny_data["held"], min_agreement=0.0)
    assert m["parity"]["passed"] and m["parity"]["checks"]["onnx_int8"]["agreement"] < 0.99


def test_failed_export_keeps_the_previous_bundle(bundles, tiny_runs, tiny_data, black_calib, tmp_path):
    out = tmp_path / "b"
    shutil.copytree(bundles["fp32"], out)
    before = (out / "manifest.json").read_text()
    with pytest.raises(ExportError, match="parity failed"):
        export_bundle(tiny_runs["mlp"], out, int8=True, calib=black_calib, parity=tiny_data["held"])
    assert (out / "manifest.json").read_text() == before and load(out).precision == "fp32"


def test_cli_writes_a_bundle_and_a_summary(tiny_runs, tiny_data, tmp_path, capsys):
    rc = main([str(tiny_runs["mlp"] / "policy.pt"), "--out", str(tmp_path / "b"), "--parity", str(tiny_data["held"])])
    out = capsys.readouterr().out
    assert rc == 0 and "| policy.onnx | policy |" in out and "onnx_fp32" in out
    assert load(tmp_path / "b").kind == "onnx"


def test_cli_json_is_the_manifest_and_nothing_else(tiny_runs, tiny_data, tmp_path, capsys):
    rc = main([str(tiny_runs["xgb"]), "--out", str(tmp_path / "h"), "--parity", str(tiny_data["held"]), "--json"])
    m = json.loads(capsys.readouterr().out)  # the tree compiler's log must not leak into stdout
    assert rc == 0 and m == json.loads((tmp_path / "h" / "manifest.json").read_text())


@pytest.mark.parametrize("case", ["missing", "corrupt", "no_xgb_head", "int8_without_calib", "bad_opset"])
def test_cli_bad_input_is_one_line_and_exit_2(case, tiny_runs, tmp_path, capsys):
    ckpt = tiny_runs["mlp"]
    extra = []
    if case == "missing":
        ckpt = tmp_path / "nope"
    elif case == "corrupt":
        ckpt = tmp_path / "policy.pt"
        ckpt.write_bytes(b"not a checkpoint")
    elif case == "no_xgb_head":
        ckpt = tmp_path / "run"
        ckpt.mkdir()
        shutil.copy(tiny_runs["xgb"] / "policy.pt", ckpt)
    elif case == "int8_without_calib":
        extra = ["--int8"]
    else:
        extra = ["--opset", "13"]
    rc = main([str(ckpt), "--out", str(tmp_path / "b"), *extra])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and err.startswith("edge-export: error:")
    assert "Traceback" not in err and not (tmp_path / "b").exists()
    want = {"missing": "not found", "corrupt": "not a readable", "no_xgb_head": "head.xgb.json",
            "int8_without_calib": "--calib", "bad_opset": "opset"}[case]
    assert want in err


def test_tampered_missing_and_wrong_version_hybrid_refused(bundles, tmp_path):
    b = tmp_path / "b"
    shutil.copytree(bundles["hybrid"], b)
    with open(b / "backbone.onnx", "r+b") as f:
        f.seek(200)
        f.write(b"\xff\xfe")
    with pytest.raises(BundleError, match="backbone.onnx: sha256 does not match"):
        load(b)
    shutil.copy(bundles["hybrid"] / "backbone.onnx", b / "backbone.onnx")
    (b / "head.treelite").unlink()
    with pytest.raises(BundleError, match="head.treelite .tree_head. is missing"):
        load(b)
    shutil.copy(bundles["hybrid"] / "head.treelite", b / "head.treelite")
    m = json.loads((b / "manifest.json").read_text())
    (b / "manifest.json").write_text(json.dumps(m | {"format_version": 2}))
    with pytest.raises(BundleError, match="format_version 2 is not supported"):
        load(b)


@pytest.mark.parametrize("name", ["int8", "hybrid"])
def test_act_rejects_wrong_shapes_and_dtypes(bundles, name):
    p = load(bundles[name])
    img = make_arrays(1, seed=4)[0][0]
    with pytest.raises(InputError, match="expects 64x64"):
        p.act(img[:32])
    with pytest.raises(InputError, match="dtype must be uint8"):
        p.act(img.astype(np.float32))
    with pytest.raises(InputError, match="shape"):
        p.act(img[None, None])
    with pytest.raises(InputError, match="uint8"):
        p.predict_proba(img[None].astype(np.int16))
    assert p.act(np.repeat(img[:, :, None], 3, 2)).action == p.act(img).action


@pytest.mark.parametrize("name", ["int8", "hybrid"])
def test_runtime_never_imports_torch(bundles, name):
    code = ("import sys, numpy as np; import edgebc.runtime as r; p = r.load(sys.argv[1], threads=1); "
            "d = p.act(np.zeros((64, 64), np.uint8)); p.act_batch([np.zeros((64, 64), np.uint8)] * 2); "
            "bad = [m for m in sys.modules if m == 'torch' or m.startswith('torch.')]; "
            "assert not bad, bad; print(d.action, getattr(p.backend, 'engine', 'onnxruntime'))")
    r = subprocess.run([sys.executable, "-c", code, str(bundles[name])], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[0] in ("forward", "left", "right", "stop")


@pytest.mark.parametrize("method", ["entropy", "percentile"])
def test_other_calibration_methods_export_and_are_recorded(method, tiny_runs, tiny_data, tmp_path):
    # 70 frames: not a whole number of the reader's batches of 16 (the default 300 is not either), which is
    # what onnxruntime's histogram calibrators once failed on
    m = export_bundle(tiny_runs["mlp"], tmp_path / "b", int8=True, calib=tiny_data["calib"], calib_method=method,
                      calib_size=70, parity=tiny_data["held"], min_agreement=0.95)
    assert m["quantization"]["calibration"] == {"method": method, "frames": 70}
    assert load(tmp_path / "b").predict_proba(make_arrays(8, seed=5)[0]).shape == (8, 4)


def test_unknown_calibration_method_is_refused(tiny_runs, tmp_path):
    with pytest.raises(ExportError, match="calibration method"):
        export_bundle(tiny_runs["mlp"], tmp_path / "b", int8=True, calib_method="kl")


def test_without_a_compiler_the_bundle_ships_gtil_only(tiny_runs, tiny_data, tmp_path, monkeypatch):
    from edgebc.export import trees

    monkeypatch.setattr(trees, "compiler", lambda: None)
    with pytest.warns(UserWarning, match="gcc"):
        m = export_bundle(tiny_runs["xgb"], tmp_path / "h", parity=tiny_data["held"])
    assert "tree_head_lib" not in {a["role"] for a in m["artifacts"]} and not (tmp_path / "h" / "head.so").exists()
    assert "gcc" in m["tree_head"]["not_compiled_because"] and m["parity"]["checks"]["bundle"]["engine"] == "gtil"
    assert load(tmp_path / "h").backend.engine == "gtil"
