"""Fixtures shared across the test tree. Per-package fixtures live in tests/<package>/conftest.py."""
from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def toy_bundle(tmp_path_factory) -> Path:
    """A torch-free ONNX bundle (see edgebc.testing.toybundle) for runtime, profiler and server tests."""
    from edgebc.testing.toybundle import write_toy_bundle

    return write_toy_bundle(tmp_path_factory.mktemp("toy") / "bundle")


@pytest.fixture(scope="session")
def lean_python(tmp_path_factory) -> Path:
    """The python of a fresh venv holding only the base install (edgebc.testing.leanvenv); ~25 s, once per session."""
    from edgebc.testing.leanvenv import make_lean_venv, source_tree

    if source_tree() is None:
        pytest.skip("needs the edgebc source tree to build the wheel from")
    root = tmp_path_factory.mktemp("lean")
    return make_lean_venv(root / "venv", root / "wheels")


@pytest.fixture(scope="session")
def toy_int8_bundle(tmp_path_factory) -> Path:
    from edgebc.testing.toybundle import write_toy_int8_bundle

    return write_toy_int8_bundle(tmp_path_factory.mktemp("toy8") / "bundle")


@pytest.fixture(scope="session")
def toy_hybrid_bundle(tmp_path_factory) -> Path:
    """A torch-free hybrid bundle with a compiled tree library, signed: its key is ``trusted.pub`` beside it."""
    from edgebc.testing.toybundle import sign_toy_bundle, write_toy_hybrid_bundle

    root = tmp_path_factory.mktemp("toyh")
    bundle = write_toy_hybrid_bundle(root / "bundle")
    sign_toy_bundle(bundle, root / "keys").rename(root / "trusted.pub")
    return bundle
