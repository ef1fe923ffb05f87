"""Training end to end on a tiny synthetic dataset: learns, writes a complete run folder, reproduces."""
from __future__ import annotations

import csv
import json

import numpy as np

from edgebc.bc.augment import AugmentConfig
from edgebc.bc.checkpoint import load_checkpoint
from edgebc.bc.evaluate import evaluate_checkpoint, predict_proba
from edgebc.bc.train import TrainConfig, train
from edgebc.runtime.dataset import load_dataset


def test_tiny_dataset_trains_well_above_chance(mlp_run):
    m = mlp_run.metrics
    assert m["test"]["accuracy"] > 0.8  # chance is 0.25 on four balanced actions
    assert m["pretrained"] is None and m["params"] <= 100_000 and 0 < m["mflops"] < 20


def test_run_folder_is_complete_and_self_describing(mlp_run):
    out = mlp_run.out_dir
    for name in (
        "policy.pt",
        "metrics.json",
        "confusion.png",
        "curve.csv",
        "curve.png",
        "split.json",
        "config.json",
        "train.log",
    ):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    for part in ("train", "val", "test"):
        assert {"accuracy", "macro", "weighted", "per_class", "confusion"} <= set(metrics[part])
        assert np.asarray(metrics[part]["confusion"]).sum() == metrics[part]["n"]
    with open(out / "curve.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == metrics["epochs_run"] >= 1
    assert TrainConfig.from_dict(json.loads((out / "config.json").read_text())) == TrainConfig(
        epochs=8, batch_size=32, threads=1, patience=8, augment=AugmentConfig(enabled=False)
    )
    assert "training from scratch" in (out / "train.log").read_text()
    ck = load_checkpoint(out)
    assert ck.meta["data_hash"] == metrics["data_hash"] and ck.meta["train_config"]["epochs"] == 8


def test_checkpoint_predicts_identically_after_reload(mlp_run, tiny_dataset):
    ds = load_dataset(tiny_dataset, progress=False)
    a = predict_proba(load_checkpoint(mlp_run.checkpoint), ds.images[:64])
    b = predict_proba(load_checkpoint(mlp_run.out_dir), ds.images[:64])
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a.sum(1), 1, atol=1e-5)


def test_eval_of_whole_dataset_matches_the_split_metrics(mlp_run, tiny_dataset):
    m = evaluate_checkpoint(mlp_run.checkpoint, tiny_dataset, progress=False)
    parts = [mlp_run.metrics[p] for p in ("train", "val", "test")]
    correct = sum(p["accuracy"] * p["n"] for p in parts)
    assert m["n"] == sum(p["n"] for p in parts)
    assert abs(m["accuracy"] * m["n"] - correct) < 1e-6
    assert m["trained_on_same_data"]


def test_xgboost_head_on_frozen_embeddings(mlp_run, tiny_dataset, tmp_path):
    cfg = TrainConfig(head="xgboost", init=str(mlp_run.checkpoint), epochs=0, threads=1)
    r = train(cfg, tiny_dataset, tmp_path / "xgb", verbose=False)
    assert (r.out_dir / "head.xgb.json").is_file()
    ck = load_checkpoint(r.out_dir)
    assert ck.head == "xgboost" and ck.xgb_path == r.out_dir / "head.xgb.json"
    assert r.metrics["test"]["accuracy"] > 0.8
    # Evaluation goes through the trees: its accuracy over all frames is the split-weighted one.
    m = evaluate_checkpoint(ck, tiny_dataset, progress=False)
    parts = [r.metrics[p] for p in ("train", "val", "test")]
    assert abs(m["accuracy"] * m["n"] - sum(p["accuracy"] * p["n"] for p in parts)) < 1e-6
    ds = load_dataset(tiny_dataset, progress=False)
    np.testing.assert_array_equal(
        predict_proba(ck, ds.images[:32]), predict_proba(load_checkpoint(r.checkpoint), ds.images[:32])
    )


def test_same_seed_same_metrics(tiny_dataset, tmp_path):
    cfg = TrainConfig(epochs=2, batch_size=64, threads=1, seed=7)
    a = train(cfg, tiny_dataset, tmp_path / "a", verbose=False).metrics
    b = train(cfg, tiny_dataset, tmp_path / "b", verbose=False).metrics
    for part in ("train", "val", "test"):
        assert a[part]["confusion"] == b[part]["confusion"]
    assert (tmp_path / "a" / "curve.csv").read_text() == (tmp_path / "b" / "curve.csv").read_text()
