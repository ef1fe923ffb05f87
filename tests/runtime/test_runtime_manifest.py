"""Every malformed bundle is refused at load with one line: the manifest schema, artifact paths, the graph's input."""
from __future__ import annotations

import json
import os
import shutil

import pytest

from edgebc.runtime import BundleError, ImageSpec, load
from edgebc.runtime.profiler import main as profile_main


def _copy(toy_bundle, tmp_path):
    b = tmp_path / "b"
    shutil.copytree(toy_bundle, b)
    return b


def _edit(bundle, fn):
    p = bundle / "manifest.json"
    m = json.loads(p.read_text())
    fn(m)
    p.write_text(json.dumps(m))


def _art(m):
    return m["artifacts"][0]


# Each edit once raised a TypeError/KeyError traceback, allocated without bound, or failed only at the first act().
BAD_MANIFESTS = {
    "classes_null": (lambda m: m.update(classes=None), "classes: expected `array`, got `null`"),
    "path_int": (lambda m: _art(m).update(path=123), "artifacts[0].path: expected `str`, got `int`"),
    "artifact_string": (lambda m: m.update(artifacts=["model.onnx"]), "artifacts[0]: expected `object`, got `str`"),
    "output_null": (lambda m: m.update(output=None), "output: expected `object`, got `null`"),
    "image_spec_string": (lambda m: m.update(image_spec="big"), "image_spec: expected `object`, got `str`"),
    "fractional_size": (
        lambda m: m["image_spec"].update(height=32.5), "image_spec.height: expected `int`, got `float`"
    ),
    "absurd_size": (
        lambda m: m["image_spec"].update(height=100000, width=100000), "image_spec.height: expected `int` <= 1024"
    ),
    "bool_size": (lambda m: m["image_spec"].update(width=True), "image_spec.width: expected `int`, got `bool`"),
    "unknown_field": (lambda m: m.update(stop_sings=[]), "unknown field `stop_sings`"),
    "artifact_junk": (lambda m: _art(m).update(exec="rm -rf ~"), "unknown field `exec`"),
    "bad_sha256": (lambda m: _art(m).update(sha256="abc"), "artifacts[0].sha256"),
    "negative_bytes": (lambda m: _art(m).update(bytes=-1), "artifacts[0].bytes: expected `int` >= 0"),
    "unknown_role": (lambda m: _art(m).update(role="plugin"), "invalid enum value 'plugin'"),
    "duplicate_role": (lambda m: m["artifacts"].append(dict(_art(m))), "two artifacts have role 'policy'"),
    "no_policy": (lambda m: _art(m).update(role="reference"), "needs an artifact with role 'policy'"),
    "input_disagrees": (lambda m: m["input"].update(shape=[None, 1, 32, 32]), "input.shape [None, 1, 32, 32]"),
    "pixel_encoding": (lambda m: m["image_spec"].update(path_value=200), "image_spec.path_value"),
    "absolute_path": (lambda m: _art(m).update(path="/etc/passwd"), "must stay inside the bundle"),
    "parent_path": (lambda m: _art(m).update(path="../model.onnx"), "must stay inside the bundle"),
    "wrong_output_name": (lambda m: m["output"].update(name="logitz"), "names output 'logitz', the graph has probs"),
}


@pytest.mark.parametrize("case", sorted(BAD_MANIFESTS))
def test_type_confused_manifest_is_one_line_at_load(case, toy_bundle, tmp_path, capsys):
    edit, want = BAD_MANIFESTS[case]
    b = _copy(toy_bundle, tmp_path)
    _edit(b, edit)
    with pytest.raises(BundleError) as e:
        load(b)
    msg = str(e.value)
    assert want in msg and "\n" not in msg
    assert str(b / "manifest.json") in msg or str(b) in msg  # names the file
    # and a CLI that loads bundles says it in one line, exit 2, no traceback
    rc = profile_main([str(b), "--frames", "100", "--min-seconds", "0", "--warmup", "1", "--out", str(tmp_path / "p")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("edge-profile: error:") and len(err.splitlines()) == 1 and want in err
    assert not (tmp_path / "p").exists()


def test_non_object_and_non_json_manifests_are_one_line(toy_bundle, tmp_path):
    b = _copy(toy_bundle, tmp_path)
    for text, want in (("[1, 2]", "must hold a JSON object, not list"), ("{not json", "is not valid JSON"),
                       ('"a string"', "not str")):
        (b / "manifest.json").write_text(text)
        with pytest.raises(BundleError, match=want):
            load(b)


def test_image_spec_that_disagrees_with_the_graph_is_refused_at_load(tmp_path):
    from edgebc.testing.toybundle import write_toy_bundle

    b = write_toy_bundle(tmp_path / "b", 64, 64)  # the graph takes 64x64
    _edit(b, lambda m: m.update(image_spec=ImageSpec(32, 32).to_dict()) or m["input"].update(shape=[None, 1, 32, 32]))
    with pytest.raises(BundleError, match=r"the graph takes image \[.N., 1, 64, 64\].*image_spec is 32x32"):
        load(b)


def test_symlinked_artifact_is_refused_even_inside_the_bundle(toy_bundle, tmp_path):
    b = _copy(toy_bundle, tmp_path)
    (b / "model.onnx").rename(b / "real.onnx")
    (b / "model.onnx").symlink_to("real.onnx")
    with pytest.raises(BundleError, match="model.onnx .policy. is a symlink"):
        load(b)


def test_artifact_resolving_outside_the_bundle_is_refused(toy_bundle, tmp_path):
    b = _copy(toy_bundle, tmp_path)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    shutil.move(b / "model.onnx", outside / "model.onnx")
    (b / "sub").symlink_to(outside)  # a folder link: the artifact's own name is no symlink
    _edit(b, lambda m: _art(m).update(path="sub/model.onnx"))
    with pytest.raises(BundleError, match="outside the bundle folder"):
        load(b)


def test_directory_artifact_is_refused(toy_bundle, tmp_path):
    b = _copy(toy_bundle, tmp_path)
    (b / "model.onnx").unlink()
    (b / "model.onnx").mkdir()
    with pytest.raises(BundleError, match="is a folder, not a regular file"):
        load(b)


@pytest.mark.timeout(30)  # opening a FIFO for reading blocks until a writer comes: the check must not open it
def test_fifo_artifact_and_fifo_manifest_are_refused_without_blocking(toy_bundle, tmp_path):
    b = _copy(toy_bundle, tmp_path)
    (b / "model.onnx").unlink()
    os.mkfifo(b / "model.onnx")
    with pytest.raises(BundleError, match="is a FIFO, not a regular file"):
        load(b)
    (b / "manifest.json").unlink()
    os.mkfifo(b / "manifest.json")
    with pytest.raises(BundleError, match="FIFO"):
        load(b)


def test_image_spec_is_bounded_and_integral():
    assert ImageSpec(8, 1024).shape == (8, 1024)
    for bad in ((4, 64), (64, 2048), (32.5, 64), ("64", 64), (True, 64)):
        with pytest.raises(ValueError):
            ImageSpec(*bad)
    with pytest.raises(ValueError, match="image_spec.width: expected `int` <= 1024"):
        ImageSpec.from_dict({"height": 64, "width": 100000})
