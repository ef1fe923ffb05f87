"""The runtime's core contract on a toy bundle: act, act_batch, input checks, manifest and hash checks."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from edgebc.runtime import ACTIONS, BundleError, InputError, load


def _line_image(x: int) -> np.ndarray:
    img = np.zeros((64, 64), np.uint8)
    cv2.line(img, (32, 63), (x, 20), 255, 2)
    return img


def test_act_reads_where_the_path_goes(toy_bundle):
    policy = load(toy_bundle, threads=1)
    assert policy.act(_line_image(2)).action == "left"
    assert policy.act(_line_image(61)).action == "right"
    d = policy.act(_line_image(32))
    assert d.action == "forward" and d.action_id == 0
    assert d.probs.shape == (4,) and abs(float(d.probs.sum()) - 1) < 1e-5
    assert d.latency_ms > 0


def test_act_batch_matches_act(toy_bundle):
    policy = load(toy_bundle)
    imgs = [_line_image(x) for x in (2, 32, 61)]
    batch = policy.act_batch(imgs)
    for img, b in zip(imgs, batch):
        single = policy.act(img)
        assert b.action == single.action
        np.testing.assert_allclose(b.probs, single.probs, atol=1e-6)


def test_channels_accepted_and_bad_inputs_refused(toy_bundle):
    policy = load(toy_bundle)
    img = _line_image(2)
    assert policy.act(img[:, :, None]).action == "left"
    assert policy.act(np.repeat(img[:, :, None], 3, axis=2)).action == "left"
    with pytest.raises(InputError, match="expects 64x64"):
        policy.act(np.zeros((32, 32), np.uint8))
    assert policy.act(cv2.resize(img, (128, 128)), resize=True).action == "left"
    with pytest.raises(InputError, match="dtype"):
        policy.act(img.astype(np.float32))
    with pytest.raises(InputError, match="shape"):
        policy.act(np.zeros((64, 64, 2), np.uint8))


def test_tampered_missing_and_wrong_version_refused(toy_bundle, tmp_path):
    b = tmp_path / "b"
    shutil.copytree(toy_bundle, b)
    with open(b / "model.onnx", "r+b") as f:
        f.seek(100)
        f.write(b"\x00\x01\x02")
    with pytest.raises(BundleError, match="sha256"):
        load(b)
    (b / "model.onnx").unlink()
    with pytest.raises(BundleError, match="missing"):
        load(b)
    shutil.rmtree(b)
    shutil.copytree(toy_bundle, b)
    m = json.loads((b / "manifest.json").read_text())
    m["format_version"] = 99
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="format_version"):
        load(b)
    with pytest.raises(BundleError, match="not found"):
        load(tmp_path / "nope")


def test_classes_are_the_shared_action_space(toy_bundle):
    assert load(toy_bundle).manifest["classes"] == list(ACTIONS)


def test_action_ids_are_names_or_ascii_digits_only():
    from edgebc.runtime.actions import action_id

    assert [action_id(v) for v in ("left", "fwd", " STOP ", 2, "3")] == [1, 0, 3, 2, 3]
    for bad in ("\u0663", "\uff13", "4", -1, True, "jump"):  # Arabic-Indic 3, fullwidth 3, out of range
        with pytest.raises(ValueError):
            action_id(bad)


def test_thread_count_is_honoured(toy_bundle):
    for threads in (1, 2):
        so = load(toy_bundle, threads=threads).backend.session.get_session_options()
        assert (so.intra_op_num_threads, so.inter_op_num_threads) == (threads, 1)
        # one thread: no spinning, so the control loop keeps its core
        assert so.get_session_config_entry("session.intra_op.allow_spinning") == ("0" if threads == 1 else "1")
    with pytest.raises(ValueError, match="threads"):
        load(toy_bundle, threads=0)


def test_predict_proba_matches_act_and_checks_its_input(toy_bundle):
    policy = load(toy_bundle)
    imgs = np.stack([_line_image(x) for x in (2, 32, 61)])
    probs = policy.predict_proba(imgs)
    assert probs.shape == (3, 4) and probs.dtype == np.float32
    assert [ACTIONS[i] for i in probs.argmax(1)] == ["left", "forward", "right"]
    with pytest.raises(InputError, match="N x 64 x 64 uint8"):
        policy.predict_proba(imgs[:, :32])
    with pytest.raises(InputError, match="N x 64 x 64 uint8"):
        policy.predict_proba(imgs.astype(np.float32))
    d = policy.act(imgs[0]).to_dict()
    assert d["action"] == "left" and set(d["probs"]) == set(ACTIONS)


def test_corrupt_model_with_matching_hash_is_a_bundle_error(toy_bundle, tmp_path):
    from edgebc.runtime.manifest import sha256_file

    b = tmp_path / "b"
    shutil.copytree(toy_bundle, b)
    (b / "model.onnx").write_bytes(b"not an onnx model")
    m = json.loads((b / "manifest.json").read_text())
    m["artifacts"][0].update(sha256=sha256_file(b / "model.onnx"), bytes=(b / "model.onnx").stat().st_size)
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="onnxruntime cannot load"):
        load(b)


def test_atomic_outputs_follow_the_umask_not_mkstemp_owner_only(tmp_path):
    import os
    import stat

    from edgebc.runtime.atomic import atomic_write_text, staged_dir

    umask = os.umask(0)
    os.umask(umask)
    f = atomic_write_text(tmp_path / "a.txt", "x")
    with staged_dir(tmp_path / "d") as d:
        (d / "inner").write_text("y")
    assert stat.S_IMODE(f.stat().st_mode) == 0o666 & ~umask  # mkstemp alone gives 0o600
    assert stat.S_IMODE((tmp_path / "d").stat().st_mode) == 0o777 & ~umask
