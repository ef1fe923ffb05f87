"""The base install (`pip install edgebc`, no extras) in a fresh venv: it acts on int8 and compiled hybrid bundles
with no OpenCV, matplotlib, scipy, treelite, tl2cgen or torch, and every optional part says which extra it needs."""
from __future__ import annotations

import subprocess

import numpy as np

from edgebc.testing.leanvenv import distributions, probe


def test_base_install_holds_only_the_runtime_and_its_requirements(lean_python):
    names = {n.lower() for n in distributions(lean_python)}
    assert {"edgebc", "numpy", "onnxruntime"} <= names
    assert not names & {"opencv-python-headless", "matplotlib", "scipy", "treelite", "tl2cgen", "torch", "tqdm",
                        "psutil", "xgboost"}


def test_acts_on_an_int8_and_a_compiled_hybrid_bundle_without_the_heavy_packages(
    lean_python, toy_int8_bundle, toy_hybrid_bundle
):
    from edgebc.runtime import load

    key = toy_hybrid_bundle.parent / "trusted.pub"  # the hybrid bundle is signed: its library may run
    for bundle in (toy_int8_bundle, toy_hybrid_bundle):
        r = probe(lean_python, bundle, trusted_key=key)
        assert r["importable"] == [] and r["loaded"] == [], r  # none of FORBIDDEN can even be imported
        img = np.zeros((64, 64), np.uint8)
        img[:, 32] = 255
        here = load(bundle, trusted_keys=[key]).act(img)  # the full install, same frame: the lean one decides the same
        assert r["action"] == here.action
        np.testing.assert_allclose(r["probs"], here.probs, atol=1e-6)
    assert probe(lean_python, toy_hybrid_bundle, trusted_key=key)["engine"] == "tl2cgen"  # the library, via ctypes


def test_an_untrusted_library_without_treelite_is_one_line(lean_python, toy_hybrid_bundle):
    import pytest

    with pytest.raises(RuntimeError, match=r"treelite is not installed for the portable fallback: pip install"):
        probe(lean_python, toy_hybrid_bundle)  # no trusted key: head.so is not loaded, and gtil is not there


MISSING = r"""
import sys, numpy as np
from edgebc.runtime.cli import progress
from edgebc.runtime.errors import MissingExtra
from edgebc.runtime.imagespec import as_gray
assert sum(progress(range(5), desc="x")) == 10  # no tqdm: the work runs, with no bar
with progress(total=3) as bar:
    bar.update(2); bar.set_postfix_str("ok")
assert as_gray(np.full((8, 8, 3), 200, np.uint8), (8, 8)).dtype == np.uint8  # colour arrays need no OpenCV
for call in (lambda: as_gray(np.zeros((16, 16), np.uint8), (8, 8), resize=True),
             lambda: __import__("edgebc.runtime.dataset", fromlist=["x"]).load_dataset(sys.argv[1])):
    try:
        call()
    except MissingExtra as e:
        print(e)
"""


def test_optional_parts_name_their_extra_in_one_line(lean_python, tmp_path):
    from edgebc.testing.synthpaths import write_dataset

    ds = write_dataset(tmp_path / "ds", n=4, episodes=1)
    r = subprocess.run([str(lean_python), "-c", MISSING, str(ds)], capture_output=True, text=True, cwd="/")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 2 and all("pip install 'edgebc[images]'" in x and "cv2 is not installed" in x for x in lines)


def test_compiled_library_through_ctypes_matches_tl2cgen_and_gtil(toy_hybrid_bundle):
    import tl2cgen
    import treelite

    from edgebc.runtime.treelib import CompiledTrees

    lib = CompiledTrees(toy_hybrid_bundle / "head.so")
    assert (lib.num_feature, lib.num_target, lib.num_class, lib.threshold_type) == (3, 1, [4], "float32")
    x = np.random.default_rng(0).uniform(0, 1.2, (200, 3)).astype(np.float32)
    x[5, 1] = np.nan  # a missing feature takes the trees' default branch in every engine
    ours = lib.predict(x)
    ref = tl2cgen.Predictor(str(toy_hybrid_bundle / "head.so"), nthread=1).predict(tl2cgen.DMatrix(x))
    np.testing.assert_array_equal(ours, ref.reshape(len(x), -1))
    model = treelite.Model.deserialize(str(toy_hybrid_bundle / "head.treelite"))
    np.testing.assert_allclose(ours, treelite.gtil.predict(model, x).reshape(len(x), -1), atol=1e-6)

