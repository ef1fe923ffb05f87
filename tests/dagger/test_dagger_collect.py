"""edge-collect --driver: a policy drives on a share 1 - beta of the steps; every label is still the expert's."""
from __future__ import annotations

import json

import numpy as np
import pytest

from edgebc.runtime.actions import ACTIONS
from edgebc.runtime.dataset import COLUMNS, load_dataset
from edgebc.runtime.imagespec import ImageSpec
from edgebc.simharness.collect import DRIVER_COLUMNS, main
from edgebc.simharness.drivers.expert import label_from_image
from edgebc.simharness.world.render import PathRenderer

ARGS = ["--routes", "2", "--workers", "1", "--town-seed", "3", "--seed", "5", "--latency-ms", "0"]


@pytest.fixture(scope="module")
def expert_only(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "expert"
    assert main(["--out", str(out), *ARGS]) == 0
    return out


def test_policy_states_are_labelled_by_the_expert(toy_bundle, expert_only, tmp_path, capsys):
    out = tmp_path / "mixed"
    assert main(["--out", str(out), *ARGS, "--driver", str(toy_bundle), "--beta", "0.5"]) == 0
    assert "driven by the policy on" in capsys.readouterr().out
    ds = load_dataset(out, progress=False)
    header = (out / "labels.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == (*COLUMNS, *DRIVER_COLUMNS)
    drivers = ds.context["driver"]
    share = float(np.mean(drivers == "policy"))
    assert 0.4 < share < 0.6 and len(ds) > 200  # beta 0.5 per step
    meta = json.loads((out / "meta.json").read_text())
    assert meta["driver"]["beta"] == 0.5 and meta["driver"]["policy_share"] == pytest.approx(share, abs=1e-3)
    assert meta["driver"]["frames_by_driver"]["policy"] == int((drivers == "policy").sum())
    # the label is the expert's: without noise it is exactly what the rule reads off the stored image (where the
    # policy has driven the path out of view the expert steers by geometry, which no image shows)...
    renderer = PathRenderer(ImageSpec.from_dict(meta["image_spec"]))
    read = [label_from_image(im, renderer) for im in ds.images]
    seen = [i for i, r in enumerate(read) if r is not None]
    assert len(seen) > 0.8 * len(ds) and [read[i] for i in seen] == ds.actions[seen].tolist()
    # ...and not what the policy chose, which the policy_action column keeps
    chosen = np.array([ACTIONS.index(a) for a in ds.context["policy_action"]])
    assert (chosen != ds.actions).mean() > 0.05
    # the policy took the scooter where the expert never drove: same routes, other poses
    ref = load_dataset(expert_only, progress=False)
    n = min(len(ds), len(ref))
    xy = np.c_[ds.context["x"].astype(float), ds.context["y"].astype(float)][:n]
    xy_ref = np.c_[ref.context["x"].astype(float), ref.context["y"].astype(float)][:n]
    assert np.allclose(xy[0], xy_ref[0], atol=1e-3)  # the same start
    assert np.hypot(*(xy - xy_ref).T).max() > 1.0


def test_beta_one_with_a_driver_is_the_expert_collection(toy_bundle, expert_only, tmp_path):
    out = tmp_path / "beta1"
    assert main(["--out", str(out), *ARGS, "--driver", str(toy_bundle), "--beta", "1"]) == 0
    ds, ref = load_dataset(out, progress=False), load_dataset(expert_only, progress=False)
    assert set(ds.context["driver"]) == {"expert"}
    np.testing.assert_array_equal(ds.actions, ref.actions)
    np.testing.assert_array_equal(ds.images, ref.images)


def test_policy_driving_under_noise_records_who_drove(toy_bundle, tmp_path):
    out = tmp_path / "noisy"
    assert main(["--out", str(out), *ARGS, "--driver", str(toy_bundle), "--beta", "0",
                 "--noise", "consumer", "--localizer", "fused"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["driver"]["policy_share"] == 1.0 and meta["perturbations"]["noise"] == "consumer"
    assert meta["latency_ms"] == 0.0


@pytest.mark.parametrize("extra, message", [
    (["--beta", "0.5"], "give the bundle too"),
    (["--driver", "{missing}", "--beta", "0.5"], "not found"),
    (["--driver", "{toy}", "--size", "96"], "sees 64x64 camera images"),
    (["--driver", "{toy}", "--beta", "1.5"], "--beta"),
])
def test_bad_driver_options_are_one_line_errors(toy_bundle, tmp_path, capsys, extra, message):
    extra = [e.format(missing=tmp_path / "nope", toy=toy_bundle) for e in extra]
    assert main(["--out", str(tmp_path / "o"), *ARGS, *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()
