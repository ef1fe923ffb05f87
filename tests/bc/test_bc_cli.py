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
