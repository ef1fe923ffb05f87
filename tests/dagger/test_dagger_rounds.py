"""edge-dagger: a round on a tiny dataset drives the policy, adds expert-labelled frames from its own states,
aggregates, retrains warm, exports and judges; bad inputs are one-line errors."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from edgebc.dagger.cli import main
from edgebc.dagger.rounds import DaggerConfig, DaggerError, run_dagger
from edgebc.dagger.schedule import beta_for
from edgebc.runtime.dataset import load_dataset
from edgebc.runtime.imagespec import ImageSpec
from edgebc.simharness.drivers.expert import label_from_image
from edgebc.simharness.world.render import PathRenderer


@pytest.fixture(scope="module")
def start(tmp_path_factory):
    """A starting run: 600 expert frames in town 3, one epoch of edgecnn."""
    from edgebc.bc.augment import AugmentConfig
    from edgebc.bc.train import TrainConfig, train
    from edgebc.simharness.collect import collect

    root = tmp_path_factory.mktemp("dagger")
    collect(str(root / "data"), frames=600, town_seeds=[3], workers=1, show_progress=False)
    cfg = TrainConfig(epochs=1, batch_size=64, threads=1, split="random", augment=AugmentConfig(enabled=False))
    train(cfg, root / "data", root / "run", verbose=False)
    return root


def _cfg(start, **kw) -> DaggerConfig:
    base = dict(run=str(start / "run"), data=str(start / "data"), rounds=1, beta_schedule="exp", beta_decay=0.5,
                frames_per_round=300, town_seeds="3", epochs=1, int8=False, routes=1, workers=1)
    return DaggerConfig(**(base | kw))


@pytest.fixture(scope="module")
def one_round(start):
    out = start / "dg"
    return out, run_dagger(_cfg(start), out, log=lambda *_: None)


def test_schedules_start_with_the_expert_and_hand_over():
    assert [beta_for(k, 4, "linear") for k in range(5)] == [1.0, 0.75, 0.5, 0.25, 0.0]
    assert [beta_for(k, 3, "exp", 0.5) for k in range(4)] == [1.0, 0.5, 0.25, 0.125]


def test_a_round_adds_expert_labelled_frames_from_the_policys_states(start, one_round):
    out, state = one_round
    assert [r["beta"] for r in state["rounds"]] == [1.0, 0.5] and state["stopped"].startswith("rounds")
    new = load_dataset(out / "round-1" / "data", progress=False)
    assert len(new) == 300
    # about half the steps were the policy's (beta 0.5), and every label is the expert's rule on the true state
    share = float(np.mean(new.context["driver"] == "policy"))
    assert 0.3 < share < 0.7 and state["rounds"][1]["policy_share"] == pytest.approx(share, abs=1e-3)
    renderer = PathRenderer(ImageSpec.from_dict(new.meta["image_spec"]))
    read = [label_from_image(im, renderer) for im in new.images]
    seen = [i for i, r in enumerate(read) if r is not None]
    assert len(seen) > 0.8 * len(new) and [read[i] for i in seen] == new.actions[seen].tolist()
    # the training data of round 1 is the starting data plus the new frames, images shared, episodes kept apart
    agg = load_dataset(out / "round-1" / "train-data", progress=False)
    base = load_dataset(start / "data", progress=False)
    assert len(agg) == len(base) + len(new)
    np.testing.assert_array_equal(agg.images[len(base):], new.images)
    np.testing.assert_array_equal(agg.actions[: len(base)], base.actions)
    assert not set(agg.episodes[: len(base)]) & set(agg.episodes[len(base):])
    first = os.stat(out / "round-1" / "train-data" / agg.files[0])
    assert first.st_ino == os.stat(start / "data" / base.files[0]).st_ino  # a hard link, not a copy


def test_every_round_keeps_its_data_run_bundle_and_scores(one_round):
    out, state = one_round
    for k in (0, 1):
        d = out / f"round-{k}"
        assert (d / "bundle" / "manifest.json").is_file() and (d / "eval" / "results.json").is_file()
        assert (d / "round.json").is_file()
    for name in ("data", "train-data", "run"):
        assert (out / "round-1" / name).is_dir()
    assert "warm start from checkpoint" in (out / "round-1" / "run" / "train.log").read_text()
    saved = json.loads((out / "rounds.json").read_text())
    assert saved["format"] == "edgebc.dagger" and len(saved["rounds"]) == 2
    md = (out / "rounds.md").read_text()
    assert "| round | β |" in md and md.count("\n| 1 | 0.5 |") == 1
    assert (out / "rounds.png").read_bytes()[:4] == b"\x89PNG"
    ev = json.loads((out / "round-1" / "eval" / "results.json").read_text())
    assert saved["rounds"][1]["scores"]["success_rate_pct"] == ev["aggregate"]["success_rate_pct"]


def test_resume_of_a_finished_run_redoes_nothing_and_refuses_other_settings(start, one_round):
    out, state = one_round
    mtime = os.stat(out / "round-1" / "run" / "policy.pt").st_mtime_ns
    again = run_dagger(_cfg(start), out, resume=True, log=lambda *_: None)
    assert [r["scores"] for r in again["rounds"]] == [r["scores"] for r in state["rounds"]]
    assert os.stat(out / "round-1" / "run" / "policy.pt").st_mtime_ns == mtime
    with pytest.raises(DaggerError, match="frames_per_round differ"):
        run_dagger(_cfg(start, frames_per_round=400), out, resume=True)


def test_bad_inputs_are_one_line_errors(start, tmp_path, capsys):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "notes.txt").write_text("keep me")
    cases = [
        ([str(tmp_path / "norun"), "--data", str(start / "data"), "--out", str(tmp_path / "o")], "no policy.pt"),
        ([str(start / "run"), "--data", str(start / "data"), "--out", str(user)], "not an edgebc DAgger folder"),
        ([str(start / "run"), "--data", str(start / "data"), "--out", str(tmp_path / "o"), "--noise", "foggy"],
         "--noise 'foggy'"),
        ([str(start / "run"), "--data", str(start / "data"), "--out", str(tmp_path / "o"), "--localizer", "fused"],
         "give --noise too"),
        ([str(start / "run"), "--data", str(start / "data"), "--out", str(start / "data")], "is the input"),
        ([str(start / "run"), "--data", str(start / "data"), "--out", str(tmp_path / "o"), "--expert-sees", "tracks"],
         "give --scenario and/or --traffic"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err and "Traceback" not in err, err
    assert (user / "notes.txt").read_text() == "keep me" and not (tmp_path / "o").exists()


def test_the_labelling_expert_can_be_the_rule_on_the_perceived_tracks(start, one_round, tmp_path, monkeypatch):
    import edgebc.simharness.collect as collect_mod
    from edgebc.dagger.rounds import _collect

    seen = {}
    monkeypatch.setattr(collect_mod, "collect", lambda out, **kw: seen.update(kw))
    _collect(_cfg(start, expert_sees="tracks"), 1, 0.5, tmp_path / "bundle", tmp_path / "data")
    assert seen["expert_sees"] == "tracks" and seen["beta"] == 0.5
    with pytest.raises(DaggerError, match="--expert-sees must be one of"):
        _cfg(start, expert_sees="radar").validate()
    # a folder written before the option was run with the privileged teacher: it resumes as that, and only as that
    out, _ = one_round
    saved = json.loads((out / "rounds.json").read_text())
    del saved["config"]["expert_sees"]
    (out / "rounds.json").write_text(json.dumps(saved))
    assert run_dagger(_cfg(start), out, resume=True, log=lambda *_: None)["config"]["expert_sees"] == "truth"
    with pytest.raises(DaggerError, match="expert_sees differ"):
        run_dagger(_cfg(start, expert_sees="tracks"), out, resume=True)
