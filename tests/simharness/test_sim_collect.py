"""edge-collect: writes a loadable dataset, is reproducible whatever the worker count, refuses bad arguments."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from edgebc.runtime.actions import ACTIONS
from edgebc.runtime.dataset import COLUMNS, load_dataset
from edgebc.runtime.imagespec import ImageSpec
from edgebc.simharness.collect import main
from edgebc.simharness.drivers.expert import label_from_image
from edgebc.simharness.world.render import PathRenderer
from edgebc.simharness.world.town import generate_town


def test_collect_writes_a_dataset_that_round_trips(tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["--out", str(out), "--routes", "2", "--workers", "1", "--town-seed", "3", "--size", "48"]) == 0
    printed = capsys.readouterr().out
    assert "| stop |" in printed and "route endings: goal: 2" in printed
    ds = load_dataset(out, progress=False)
    assert ds.images.shape[1:] == (48, 48) and len(ds) == len(ds.actions) > 100
    header = (out / "labels.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == COLUMNS
    meta = json.loads((out / "meta.json").read_text())
    assert meta["frames"] == len(ds) and meta["town_seeds"] == [3] and meta["towns"][0]["seed"] == 3
    assert sum(meta["class_counts"].values()) == len(ds) and set(meta["class_counts"]) == set(ACTIONS)
    assert meta["image_spec"]["height"] == 48
    assert set(ds.context["route"]) == {"0", "1"}  # A->B and B->A of one pair
    # every stop label has the stop disc in its image, and no other label does
    has_disc = (ds.images == 128).any(axis=(1, 2))
    assert np.array_equal(has_disc, ds.actions == 3)
    # and every label can be read back from its image alone
    renderer = PathRenderer(ImageSpec.from_dict(meta["image_spec"]))
    assert [label_from_image(im, renderer) for im in ds.images] == ds.actions.tolist()
    # and the paired routes run between the same two points, in opposite directions
    xy = np.c_[ds.context["x"].astype(float), ds.context["y"].astype(float)]
    r0, r1 = xy[ds.context["route"] == "0"], xy[ds.context["route"] == "1"]
    assert np.hypot(*(r0[0] - r1[-1])) < 5 and np.hypot(*(r1[0] - r0[-1])) < 5


def test_same_seed_same_dataset_whatever_the_worker_count(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    args = ["--frames", "150", "--town-seed", "1", "--dart-prob", "0.2"]
    assert main(["--out", str(a), "--workers", "1", *args]) == 0
    assert main(["--out", str(b), "--workers", "2", *args]) == 0
    assert main(["--out", str(c), "--workers", "1", *args[:-1], "0.0"]) == 0
    la, lb = (a / "labels.csv").read_text(), (b / "labels.csv").read_text()
    assert la == lb and la.count("\n") == 151
    for f in sorted((a / "images").iterdir())[::15]:
        assert f.read_bytes() == (b / "images" / f.name).read_bytes()
    assert (c / "labels.csv").read_text() != la  # DART noise changes where the scooter drives


def test_collect_from_a_layout_file(tmp_path):
    layout = generate_town(7, obstacles=0).save(tmp_path / "town.json")
    out = tmp_path / "ds"
    assert main(["--out", str(out), "--frames", "60", "--layout", str(layout), "--workers", "1", "--view", "bev"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    # --town-seed (default 0) seeds the routes; the layout's own params.seed is only its provenance
    assert meta["town_seeds"] == [0] and meta["towns"][0]["seed"] == 7
    assert meta["image_spec"]["view"] == "bev" and meta["frames"] == 60


def test_collect_in_towns_with_every_junction_controlled(tmp_path):
    out = tmp_path / "ds"
    assert main(["--out", str(out), "--frames", "40", "--workers", "1", "--controls", "all"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["controls"] == meta["towns"][0]["controls"] == {"lights": 0.2, "stop": 0.2, "all_way": 0.6}
    town = generate_town(0, controls="all")
    assert {t.junction for t in town.traffic_lights} | {s.junction for s in town.stop_signs} == {
        j.id for j in town.junctions
    }


@pytest.mark.parametrize("bad", [
    ["--layout", "no/such/town.json"],
    ["--size", "4"],
    ["--dart-prob", "2"],
    ["--frames", "0"],
    ["--town-seed", "abc"],
    ["--workers", "0"],
    ["--controls", "lights=0.9,all_way=0.9"],
    ["--max-repeats", "0"],  # kept no frame, so collection never ended
    ["--max-repeats", "-2"],
    ["--size", "100000"],  # ran out of memory
    ["--seed", "-1"],
    ["--encounter-s", "10"],  # without --scenario there is no encounter to end on
    ["--scenario", "jaywalker", "--encounter-s", "0"],
    ["--expert-sees", "tracks"],  # no actors, so nothing perceived to label from
])
def test_bad_arguments_give_one_line_and_exit_2(tmp_path, capsys, bad):
    out = tmp_path / "ds"
    assert (
        main(["--out", str(out), "--frames", "10", *bad] if "--frames" not in bad else ["--out", str(out), *bad]) == 2
    )
    err = capsys.readouterr().err.strip()
    assert err.startswith("edge-collect: error:") and "\n" not in err and "Traceback" not in err
    assert not out.exists()  # nothing half-written


def test_encounter_s_ends_an_episode_after_its_scenario_and_says_so(tmp_path):
    out = tmp_path / "ds"
    assert main(["--out", str(out), "--frames", "400", "--town-seed", "0", "--scenario", "jaywalker",
                 "--encounter-s", "4", "--workers", "1"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["encounter_s"] == 4 and meta["terminations"].get("encounter over", 0) >= 1
    ds = load_dataset(out, progress=False)
    by_ep = {}
    for i, e in enumerate(ds.episodes):
        by_ep.setdefault(e, []).append(float(ds.context["t"][i]))
    longest = max(max(ts) for ts in by_ep.values())
    assert longest < 60.0  # a whole route of this town takes longer; the encounter ended it


def test_expert_sees_tracks_labels_from_what_perception_reports(tmp_path):
    """The same routes and walker: the privileged expert stops for the walker; the expert on the perceived
    tracks, with a sensor that perceives nothing (0.01 m range), never labels an actor stop, so its labels
    come from the perception, not from the true state."""
    blind = tmp_path / "blind.toml"
    blind.write_text('format = "edgebc.perception"\nformat_version = 1\nrange_m = 0.01\n')
    common = ["--frames", "300", "--town-seed", "0", "--scenario", "pedestrian_crossing", "--encounter-s", "6",
              "--workers", "1", "--perception", str(blind)]
    stops = {}
    for sees in ("truth", "tracks"):
        out = tmp_path / sees
        assert main(["--out", str(out), *common, "--expert-sees", sees]) == 0
        meta = json.loads((out / "meta.json").read_text())
        assert meta.get("expert_sees", "truth") == sees
        ds = load_dataset(out, progress=False)
        stops[sees] = sum(1 for k in ds.context["label_stop"] if k == "actor")
    assert stops["truth"] > 0 and stops["tracks"] == 0


def test_expert_sees_tracks_held_labels_hold_a_yield_that_plain_tracks_let_go(tmp_path):
    """The same crosswalk routes with the default camera: the held rule (``tracks-held``) labels as many
    actor stops as the plain one and more (the held ones); the choice is recorded."""
    common = ["--frames", "300", "--town-seed", "0", "--scenario", "pedestrian_crossing", "--encounter-s", "6",
              "--workers", "1"]
    stops = {}
    for sees in ("tracks", "tracks-held"):
        out = tmp_path / sees
        assert main(["--out", str(out), *common, "--expert-sees", sees]) == 0
        assert json.loads((out / "meta.json").read_text())["expert_sees"] == sees
        ds = load_dataset(out, progress=False)
        stops[sees] = sum(1 for k in ds.context["label_stop"] if k == "actor")
    assert stops["tracks-held"] > stops["tracks"] > 0, stops


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_collection_cleanly(tmp_path, sig):
    """SIGTERM (``timeout``, ``docker stop``) ends edge-collect like Ctrl-C: nothing staged is left, no traceback."""
    exe = str(Path(sys.executable).parent / "edge-collect")
    out = tmp_path / "ds"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # As a terminal starts it: a shell without job control starts background jobs with SIGINT ignored, and Python
    # keeps an ignored SIGINT, so under `make test &` Ctrl-C would never reach the collector this test plays.
    proc = subprocess.Popen([exe, "--out", str(out), "--frames", "1000000", "--workers", "2"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".ds.*.partial/images/*.png")):  # wait until frames are being written
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig
    assert err.strip().splitlines()[-1] in ("edge-collect: terminated", "edge-collect: interrupted")
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing staged is left behind
