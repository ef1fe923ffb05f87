"""Fixtures shared across the test tree. Per-package fixtures live in tests/<package>/conftest.py."""
from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def toy_bundle(tmp_path_factory) -> Path:
    """A torch-free ONNX bundle (see edgebc.testing.toybundle) for runtime, profiler and server tests."""
    from edgebc.testing.toybundle import write_toy_bundle

    return write_toy_bundle(tmp_path_factory.mktemp("toy") / "bundle")
