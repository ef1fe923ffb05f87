"""Splits: a route split holds whole episodes out; a random split is stratified 75/15/10."""
from __future__ import annotations

import json

import numpy as np
import pytest

from edgebc.bc.data import make_split
from edgebc.runtime.dataset import load_dataset
from edgebc.runtime.errors import DatasetError


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_route_split_never_shares_an_episode(tiny_dataset, seed):
    ds = load_dataset(tiny_dataset, progress=False)
    s = make_split(ds, "route", seed=seed)
    eps = [set(ds.episodes[idx].tolist()) for idx in (s.train, s.val, s.test)]
    assert eps[0].isdisjoint(eps[1]) and eps[0].isdisjoint(eps[2]) and eps[1].isdisjoint(eps[2])
    assert all(eps)
    assert sorted(np.concatenate([s.train, s.val, s.test]).tolist()) == list(range(len(ds)))


def test_random_split_is_stratified_and_seeded(tiny_dataset):
    ds = load_dataset(tiny_dataset, progress=False)
    s = make_split(ds, "random", seed=0)
    assert (len(s.train), len(s.val), len(s.test)) == (360, 72, 48)  # 75/15/10 of 480
    for idx in (s.train, s.val, s.test):
        counts = np.bincount(ds.actions[idx], minlength=4)
        assert counts.max() - counts.min() <= 1  # balanced data stays balanced in every part
    assert make_split(ds, "random", seed=0).test.tolist() == s.test.tolist()
    assert make_split(ds, "random", seed=1).test.tolist() != s.test.tolist()


def test_split_is_saved_with_the_run(mlp_run):
    saved = json.loads((mlp_run.out_dir / "split.json").read_text())
    assert saved["kind"] == "route"
    assert set(saved["test"]["episodes"]).isdisjoint(saved["train"]["episodes"])
    assert saved["test"]["n"] == mlp_run.metrics["test"]["n"] == len(saved["test"]["files"])


def test_too_few_episodes_for_a_route_split(tmp_path):
    from edgebc.testing.synthpaths import write_dataset

    ds = load_dataset(write_dataset(tmp_path / "two", n=40, episodes=2), progress=False)
    with pytest.raises(DatasetError, match="--split random"):
        make_split(ds, "route")
