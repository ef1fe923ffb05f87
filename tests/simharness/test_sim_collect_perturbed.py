"""edge-collect under perturbations: localization noise changes the stored images but never the expert's labels,
dynamics and latency change where the expert drives, and bad presets are one-line errors."""
from __future__ import annotations

import json

import numpy as np
import pytest

from edgebc.runtime.dataset import load_dataset
from edgebc.simharness.collect import main


def test_noise_changes_the_stored_images_never_the_expert_labels(tmp_path):
    """Under localization noise the image is drawn from the estimated pose, the label from the true state:
    the labels (and the true-state context) are those of a clean collection, the images are not."""
    clean, noisy, noisy2 = tmp_path / "clean", tmp_path / "noisy", tmp_path / "noisy2"
    args = ["--frames", "120", "--town-seed", "1", "--max-repeats", "1000"]
    assert main(["--out", str(clean), "--workers", "1", *args]) == 0
    assert main(["--out", str(noisy), "--workers", "1", *args, "--noise", "consumer", "--dynamics", "nominal"]) == 0
    assert main(["--out", str(noisy2), "--workers", "2", *args, "--noise", "consumer"]) == 0
    assert (noisy / "labels.csv").read_text() == (clean / "labels.csv").read_text()
    a, b = load_dataset(clean, progress=False), load_dataset(noisy, progress=False)
    assert np.mean([not np.array_equal(x, y) for x, y in zip(a.images, b.images)]) > 0.5
    assert np.array_equal(b.images, load_dataset(noisy2, progress=False).images)  # seeded per episode, not worker
    meta = json.loads((noisy / "meta.json").read_text())["perturbations"]
    assert meta["noise"] == "consumer" and meta["noise_model"]["sigma_m"] == 2.1
    assert "true state" in meta["label"] and "estimated pose" in meta["image"]
    assert "perturbations" not in json.loads((clean / "meta.json").read_text())


def test_dynamics_and_latency_change_where_the_expert_drives(tmp_path):
    prof = tmp_path / "profile.json"
    prof.write_text(json.dumps({"format": "edgebc.profile", "format_version": 1, "samples_ms": {"total": [300.0]}}))
    args = ["--frames", "120", "--town-seed", "1", "--workers", "1"]
    runs = {}
    variants = {"clean": [], "late": ["--latency-from", str(prof)], "heavy": ["--dynamics", "heavy-rider"]}
    for name, extra in variants.items():
        assert main(["--out", str(tmp_path / name), *args, *extra]) == 0
        runs[name] = load_dataset(tmp_path / name, progress=False).context
    for name in ("late", "heavy"):
        assert not np.array_equal(runs[name]["x"], runs["clean"]["x"][: len(runs[name]["x"])]), name



@pytest.mark.parametrize("bad", [["--noise", "gps"], ["--dynamics", "icy"], ["--dynamics", "missing.toml"],
                                 ["--latency-from", "missing.json"], ["--localizer", "kalman"]])
def test_bad_perturbations_are_one_line(tmp_path, capsys, bad):
    out = tmp_path / "ds"
    assert main(["--out", str(out), "--frames", "10", *bad]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("edge-collect: error:") and "\n" not in err and "Traceback" not in err
    assert not out.exists()
