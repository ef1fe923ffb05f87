"""Session fixtures for export tests: a tiny edgecnn trained for a few seconds, its datasets and bundles.

The expensive work (training, exporting four bundles) happens once per test session.
"""
from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory) -> dict[str, Path]:
    """Two run folders sharing one trained net: ``mlp`` (policy.pt) and ``xgb`` (policy.pt + head.xgb.json)."""
    from edgebc.testing.tinymodels import write_tiny_runs

    return write_tiny_runs(tmp_path_factory.mktemp("runs"))


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> dict[str, Path]:
    """A calibration and a held-out dataset in the edge-collect format (other seeds than training)."""
    from edgebc.testing.synthpaths import write_dataset

    root = tmp_path_factory.mktemp("data")
    return {"calib": write_dataset(root / "calib", n=200, seed=1), "held": write_dataset(root / "held", n=240, seed=2)}


@pytest.fixture(scope="session")
def signing_keys(tmp_path_factory) -> dict[str, Path]:
    """An Ed25519 key pair as edge-export keygen writes it: ``private`` and ``public`` key files."""
    from edgebc.runtime.signing import generate_keypair

    priv, pub = generate_keypair(tmp_path_factory.mktemp("keys"))
    return {"private": priv, "public": pub}


@pytest.fixture(scope="session")
def bundles(tiny_runs, tiny_data, signing_keys, tmp_path_factory) -> dict[str, Path]:
    """One bundle of each kind: fp32, int8, hybrid (compiled .so, signed with ``signing_keys``) and hybrid
    without compiling (gtil)."""
    from edgebc.export import export_bundle

    root = tmp_path_factory.mktemp("bundles")
    out = {}
    common = {"parity": tiny_data["held"]}
    export_bundle(tiny_runs["mlp"], root / "fp32", **common)
    export_bundle(tiny_runs["mlp"], root / "int8", int8=True, calib=tiny_data["calib"], **common)
    export_bundle(tiny_runs["xgb"], root / "hybrid", sign_key=signing_keys["private"], **common)
    export_bundle(tiny_runs["xgb"], root / "hybrid_gtil", compile_trees=False, **common)
    for k in ("fp32", "int8", "hybrid", "hybrid_gtil"):
        out[k] = root / k
    return out
