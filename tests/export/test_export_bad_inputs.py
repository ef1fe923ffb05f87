"""A corrupt dataset meta.json or a partial policy.pt is one line and exit 2 in every CLI that reads it."""
from __future__ import annotations

import json
import shutil

import pytest
import torch

from edgebc.bc.checkpoint import CheckpointError, load_checkpoint
from edgebc.runtime import DatasetError, dataset
from edgebc.testing.synthpaths import write_dataset

BAD_METAS = {
    "truncated": ('{"format": "edgebc.dataset", "vers', "is not valid JSON"),
    "not_an_object": ("[1, 2, 3]", "must hold a JSON object, not list"),
    "bad_image_spec": (json.dumps({"image_spec": "big"}), "image_spec: expected `object`, got `str`"),
    "absurd_image_spec": (json.dumps({"image_spec": {"height": 100000}}), "image_spec.height: expected `int` <= 1024"),
    "future_version": (json.dumps({"format": "edgebc.dataset", "version": 99}), "version 99 is not supported"),
    "not_utf8": (b"\xff\xfe{}", "is not valid JSON"),
}


@pytest.fixture(scope="module")
def small_data(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("small") / "d", n=40, seed=3)


def _with_meta(small_data, tmp_path, case):
    d = tmp_path / "d"
    shutil.copytree(small_data, d)
    text = BAD_METAS[case][0]
    (d / "meta.json").write_bytes(text if isinstance(text, bytes) else text.encode())
    return d


@pytest.mark.parametrize("case", sorted(BAD_METAS))
def test_bad_meta_is_one_dataset_error(case, small_data, tmp_path):
    d = _with_meta(small_data, tmp_path, case)
    for read in (lambda p: dataset.read_meta(p), lambda p: dataset.load_dataset(p, progress=False)):
        with pytest.raises(DatasetError) as e:
            read(d)
        assert BAD_METAS[case][1] in str(e.value) and str(d / "meta.json") in str(e.value)
        assert "\n" not in str(e.value)


def _one_line(capsys, prog: str, want: str) -> None:
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"{prog}: error:") and len(err.splitlines()) == 1 and want in err, err


@pytest.mark.parametrize("case", ["truncated", "not_an_object"])
def test_every_reader_of_a_dataset_says_it_in_one_line(case, small_data, tiny_runs, toy_bundle, tmp_path, capsys):
    from edgebc.bc.cli import main as train_main
    from edgebc.export.cli import main as export_main
    from edgebc.runtime.profiler import main as profile_main
    from edgebc.serve.app import main as serve_main

    d = _with_meta(small_data, tmp_path, case)
    want = BAD_METAS[case][1]
    assert train_main([str(d), "--out", str(tmp_path / "run"), "--epochs", "1"]) == 2
    _one_line(capsys, "edge-train", want)
    assert not (tmp_path / "run").exists()
    assert train_main(["eval", str(tiny_runs["mlp"]), str(d)]) == 2
    _one_line(capsys, "edge-train", want)
    assert export_main([str(tiny_runs["mlp"]), "--out", str(tmp_path / "b"), "--parity", str(d)]) == 2
    _one_line(capsys, "edge-export", want)
    assert not (tmp_path / "b").exists()
    assert profile_main([str(toy_bundle), "--images", str(d), "--out", str(tmp_path / "p")]) == 2
    _one_line(capsys, "edge-profile", want)
    # edge-serve loads the bundle and opens the record dir before it binds a port
    assert serve_main([str(toy_bundle), "--record-dir", str(d), "--port", "0"]) == 2
    _one_line(capsys, "edge-serve", want)


def _partial_checkpoint(tiny_runs, tmp_path, edit) -> object:
    payload = torch.load(tiny_runs["mlp"] / "policy.pt", map_location="cpu", weights_only=True)
    edit(payload)
    p = tmp_path / "policy.pt"
    torch.save(payload, p)
    return p


PARTIAL = {
    "no_model": (lambda p: p.pop("model"), "missing required field `model`"),
    "no_backbone": (lambda p: p["model"].pop("backbone"), "model: object missing required field `backbone`"),
    "bad_image_spec": (lambda p: p.update(image_spec={"height": "64"}), "image_spec.height: expected `int`, got `str`"),
    "no_weights": (lambda p: p.pop("state_dict"), "holds no weights"),
    "bad_model_config": (lambda p: p["model"].update(no_such_option=1), "model config cannot be built"),
    "other_classes": (lambda p: p.update(classes=["go", "halt"]), "differ from edgebc's action space"),
}


@pytest.mark.parametrize("case", sorted(PARTIAL))
def test_partial_checkpoint_is_one_checkpoint_error(case, tiny_runs, tmp_path, capsys):
    from edgebc.export.cli import main as export_main

    edit, want = PARTIAL[case]
    p = _partial_checkpoint(tiny_runs, tmp_path, edit)
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(p)
    assert want in str(e.value) and str(p) in str(e.value)
    assert export_main([str(p), "--out", str(tmp_path / "b")]) == 2
    _one_line(capsys, "edge-export", want)
