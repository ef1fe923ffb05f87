"""edge-train --init: a warm start continues a trained run's weights, and refuses a run it cannot continue."""
from __future__ import annotations

import csv

import pytest

from edgebc.bc.augment import AugmentConfig
from edgebc.bc.cli import main
from edgebc.bc.train import TrainConfig, TrainError, train


def _first_epoch_loss(run) -> float:
    with open(run.out_dir / "curve.csv") as f:
        return float(next(csv.DictReader(f))["train_loss"])


def _cfg(**kw) -> TrainConfig:
    return TrainConfig(epochs=1, batch_size=32, threads=1, augment=AugmentConfig(enabled=False), **kw)


def test_warm_start_begins_where_the_run_left_off(mlp_run, tiny_dataset, tmp_path):
    cold = train(_cfg(), tiny_dataset, tmp_path / "cold", verbose=False)
    warm = train(_cfg(init=str(mlp_run.out_dir)), tiny_dataset, tmp_path / "warm", verbose=False)
    # the trained weights fit the data already: the warm run's very first epoch is far below a cold start's
    assert _first_epoch_loss(warm) < 0.5 * _first_epoch_loss(cold)
    assert warm.metrics["test"]["accuracy"] > cold.metrics["test"]["accuracy"]
    assert "warm start from checkpoint" in (warm.out_dir / "train.log").read_text()


def test_warm_start_refuses_another_backbone_or_image_spec(mlp_run, tmp_path):
    with pytest.raises(TrainError, match="is a edgecnn run but the backbone asked for is resnet50"):
        train(_cfg(init=str(mlp_run.out_dir), backbone="resnet50"), "unused", tmp_path / "x", verbose=False)
    with pytest.raises(TrainError, match="MLP head 64 wide, not --hidden 32"):
        train(_cfg(init=str(mlp_run.out_dir), hidden=32), "unused", tmp_path / "x", verbose=False)
    from edgebc.testing.synthpaths import write_dataset

    other = write_dataset(tmp_path / "ds80", n=64, episodes=4, size=80)
    with pytest.raises(TrainError, match="80x80 camera path images .* trained on 64x64 camera"):
        train(_cfg(init=str(mlp_run.out_dir)), other, tmp_path / "y", verbose=False)
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_cli_warm_start_errors_are_one_line(mlp_run, tiny_dataset, tmp_path, capsys):
    rc = main([str(tiny_dataset), "--out", str(tmp_path / "r"), "--init", str(mlp_run.out_dir),
               "--backbone", "mobilenet_v3_large", "--epochs", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "pass --backbone edgecnn" in err
    rc = main([str(tiny_dataset), "--out", str(tmp_path / "r"), "--init", str(tmp_path / "nothing")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "checkpoint not found" in err
