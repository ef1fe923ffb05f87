"""Fixtures for the bc tests: one tiny synthetic dataset and one short training run, shared by the module files."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    from edgebc.testing.synthpaths import write_dataset

    return write_dataset(tmp_path_factory.mktemp("bc") / "ds", n=480, episodes=12, seed=3)


@pytest.fixture(scope="session")
def mlp_run(tiny_dataset, tmp_path_factory):
    from edgebc.bc.augment import AugmentConfig
    from edgebc.bc.train import TrainConfig, train

    cfg = TrainConfig(epochs=8, batch_size=32, threads=1, patience=8, augment=AugmentConfig(enabled=False))
    return train(cfg, tiny_dataset, tmp_path_factory.mktemp("runs") / "mlp", verbose=False)
