"""edge-train on bad input: one line on stderr and exit 2, no traceback, no half-written run folder."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from edgebc.bc.cli import main
from edgebc.bc.data import load_training_data


def _copy(src, dst):
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".edgebc-cache-*"))
    return dst


def _edit_csv(path, fn):
    lines = (path / "labels.csv").read_text().splitlines()
    (path / "labels.csv").write_text("\n".join(fn(lines)) + "\n")


@pytest.mark.parametrize("case, expect", [
    ("missing_column", "missing column(s) stop"),
    ("missing_image", "not found"),
    ("unknown_label", "not one-hot"),
    ("no_dataset", "dataset not found"),
])
def test_bad_dataset_is_one_line_exit_2(tiny_dataset, tmp_path, capsys, case, expect):
    ds = tmp_path / "ds"
    if case != "no_dataset":
        _copy(tiny_dataset, ds)
    if case == "missing_column":
        _edit_csv(ds, lambda ls: [",".join(c for i, c in enumerate(row.split(",")) if i != 4) for row in ls])
    elif case == "missing_image":
        (ds / "images" / "000007.png").unlink()
    elif case == "unknown_label":
        _edit_csv(ds, lambda ls: [ls[0], ls[1].replace(",1,0,0,0,", ",1,1,0,0,", 1).replace(",0,1,0,0,", ",1,1,0,0,", 1)
                                  .replace(",0,0,1,0,", ",1,1,0,0,", 1).replace(",0,0,0,1,", ",1,1,0,0,", 1), *ls[2:]])
    rc = main([str(ds), "--out", str(tmp_path / "run"), "--epochs", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("edge-train: error:") and expect in err[0]
    assert not (tmp_path / "run").exists()


def test_eval_cli_writes_metrics_and_refuses_a_corrupt_checkpoint(mlp_run, tiny_dataset, tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert main(["eval", str(mlp_run.out_dir), str(tiny_dataset), "--out", str(out)]) == 0
    m = json.loads(out.read_text())
    assert m["n"] == 480 and np.asarray(m["confusion"]).shape == (4, 4)
    bad = tmp_path / "policy.pt"
    bad.write_bytes(b"not a checkpoint")
    capsys.readouterr()
    assert main(["eval", str(bad), str(tiny_dataset)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a readable edgebc checkpoint" in err[0]


def test_console_script_has_help_and_no_traceback(tmp_path):
    exe = shutil.which("edge-train") or str(__import__("pathlib").Path(sys.executable).parent / "edge-train")
    assert "--backbone" in subprocess.run([exe, "--help"], capture_output=True, text=True).stdout
    r = subprocess.run([exe, str(tmp_path / "nope")], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "dataset not found" in r.stderr


def test_reference_csv_and_pixel_cache(tiny_dataset, tmp_path):
    ds_dir = _copy(tiny_dataset, tmp_path / "ref")
    # The bare reference format: only file,fwd,left,right,stop.
    _edit_csv(ds_dir, lambda ls: [",".join(row.split(",")[:5]) for row in ls])
    (ds_dir / "meta.json").unlink()
    first = load_training_data(ds_dir / "labels.csv", progress=False)
    assert len(first) == 480 and list((ds_dir).glob(".edgebc-cache-*.npz"))
    # Changing an image invalidates the cache.
    import cv2

    cv2.imwrite(str(ds_dir / first.files[0]), np.full((64, 64), 255, np.uint8))
    again = load_training_data(ds_dir / "labels.csv", progress=False)
    assert again.images[0].min() == 255 and (again.images[1:] == first.images[1:]).all()


def test_weights_flag_is_recorded_and_a_bad_file_is_one_line(tiny_dataset, tmp_path, capsys):
    import torch

    from edgebc.bc.backbones import build_backbone

    w = tmp_path / "edgecnn.pt"
    torch.save(build_backbone("edgecnn").state_dict(), w)
    assert (
        main(
            [str(tiny_dataset), "--out", str(tmp_path / "run"), "--epochs", "1", "--threads", "1", "--weights", str(w)]
        )
        == 0
    )
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["pretrained"]["path"] == str(w)
    capsys.readouterr()
    (tmp_path / "bad.pt").write_text("nope")
    assert main([str(tiny_dataset), "--out", str(tmp_path / "run2"), "--weights", str(tmp_path / "bad.pt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.pt is not a readable torch state dict" in err[0]
    assert not (tmp_path / "run2").exists()


def test_eval_refuses_a_dataset_of_another_image_size(mlp_run, tmp_path, capsys):
    from edgebc.testing.synthpaths import write_dataset

    small = write_dataset(tmp_path / "small", n=16, episodes=4, size=32)
    assert main(["eval", str(mlp_run.out_dir), str(small)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "expects 64x64" in err[0]


def test_train_never_writes_over_its_dataset(tiny_dataset, tmp_path, capsys):
    project = tmp_path / "P"
    data = _copy(tiny_dataset, project / "data")
    before = sorted(p.name for p in data.iterdir())
    for argv, why in [([str(data), "--out", str(data)], "is the input"),
                      ([str(data), "--out", str(project)], "contains the input"),
                      ([str(data), "--out", str(project), "--force"], "contains the input"),
                      ([str(data), "--out", str(data / "run")], "lies inside the input")]:
        assert main([*argv, "--epochs", "1"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and why in err[0] and "epoch" not in err[0], err
        assert sorted(p.name for p in data.iterdir()) == before
    # a --config, --init or --weights file is an input too
    (project / "config.json").write_text(json.dumps({"epochs": 1}))
    assert main([str(data), "--config", str(project / "config.json"), "--out", str(project)]) == 2
    assert "contains the input" in capsys.readouterr().err


def test_an_earlier_run_is_recognised_by_its_checkpoint(mlp_run, tmp_path):
    from edgebc.bc.checkpoint import RUN_OUTPUT
    from edgebc.runtime.outputs import OutputError, check_output_dir

    check_output_dir(mlp_run.out_dir, RUN_OUTPUT)
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "policy.pt").write_bytes(b"PK not a checkpoint")
    with pytest.raises(OutputError, match="no policy.pt of format 'edgebc.checkpoint'"):
        check_output_dir(fake, RUN_OUTPUT)
    import torch

    torch.save({"format": "someone.elses", "model": {}}, fake / "policy.pt")
    with pytest.raises(OutputError, match="--force"):
        check_output_dir(fake, RUN_OUTPUT)


def test_a_flag_given_always_wins_over_the_config_file(tmp_path):
    from edgebc.bc.cli import _config_from_args, _train_parser
    from edgebc.bc.train import TrainConfig

    saved = TrainConfig(epochs=7, lr=0.01, dropout=0.3)
    saved.augment.p_hflip = 0.2
    saved.xgb.max_depth = 6
    cfg_file = tmp_path / "config.json"
    cfg_file.write_text(json.dumps(saved.to_dict()))

    def config(*flags):
        return _config_from_args(_train_parser().parse_args(["ds", "--config", str(cfg_file), *flags]))

    kept = config()
    assert (kept.epochs, kept.lr, kept.dropout, kept.augment.p_hflip, kept.xgb.max_depth) == (7, 0.01, 0.3, 0.2, 6)
    # an abbreviated flag is still the flag, and it wins
    assert config("--epo", "3").epochs == 3
    over = config("--epochs=2", "--dropout", "0", "--hflip", "0.9", "--xgb-depth", "3", "--no-augment", "--lr", "1e-3")
    assert (over.epochs, over.dropout, over.augment.p_hflip, over.xgb.max_depth) == (2, 0.0, 0.9, 3)
    assert over.augment.enabled is False and over.lr == 1e-3 and over.batch_size == saved.batch_size
    # without --config the flags apply to the defaults
    plain = _config_from_args(_train_parser().parse_args(["ds", "--head", "xgboost", "--xgb-rounds", "9"]))
    assert plain.head == "xgboost" and plain.xgb.n_estimators == 9 and plain.epochs == TrainConfig().epochs


@pytest.mark.parametrize("argv, want", [
    (["--dropout", "2"], "argument --dropout: expected a number in [0, 1), got 2.0"),
    (["--hflip", "5"], "argument --hflip: expected a number in [0, 1], got 5.0"),
    (["--threads", "0"], "argument --threads: expected an integer in [1, 1024], got 0"),
    (["--batch-size", "1"], "argument --batch-size: expected an integer in [2, 65536], got 1"),
    (["--loss", "hinge"], "argument --loss: invalid choice: 'hinge'"),
])
def test_out_of_range_flags_are_one_line(tiny_dataset, tmp_path, capsys, argv, want):
    assert main([str(tiny_dataset), "--out", str(tmp_path / "run"), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("edge-train: error:") and want in err[0], err
    assert not (tmp_path / "run").exists()


def test_a_config_file_is_held_to_the_same_ranges(tiny_dataset, tmp_path, capsys):
    cfg = tmp_path / "config.json"
    cfg.write_text(json.dumps({"dropout": 2, "augment": {"p_hflip": 5}, "epochs": "3"}))
    assert main([str(tiny_dataset), "--config", str(cfg), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dropout (--dropout): expected a number in [0, 1), got 2" in err[0]
    assert "augment.p_hflip (--hflip)" in err[0] and "epochs (--epochs): expected an integer" in err[0]
    # a flag given fixes what it names
    cfg.write_text(json.dumps({"dropout": 2}))
    from edgebc.bc.cli import _config_from_args, _train_parser

    fixed = _config_from_args(_train_parser().parse_args(["ds", "--config", str(cfg), "--dropout", "0.2"]))
    assert fixed.dropout == 0.2


def test_an_image_size_edgecnn_cannot_export_is_refused_before_training(tmp_path, capsys):
    from edgebc.testing.synthpaths import write_dataset

    small = write_dataset(tmp_path / "small", n=32, episodes=4, size=32)
    assert main([str(small), "--out", str(tmp_path / "run"), "--epochs", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "edgecnn cannot take 32x32 images" in err[0] and "--size 64" in err[0]
    assert not (tmp_path / "run").exists()
