"""The map matcher ships beside the policy: edge-collect records the filter that drew its images, edge-train
keeps that record, edge-export writes it into the bundle manifest (``localizer``), the runtime builds the filter
from it (``bundle_matcher``), and ``edge-run --localizer bundle`` drives under it. A malformed section is a
one-line error wherever it is read."""
from __future__ import annotations

import dataclasses
import json
import math

import pytest

from edgebc.runtime.errors import BundleError
from edgebc.runtime.localization import LocalizationError, MapMatchConfig, bundle_matcher
from edgebc.runtime.manifest import validate_manifest
from edgebc.simharness.judge.run_cli import main as run_main
from edgebc.simharness.perturb import load_noise
from edgebc.simharness.world.localization import lane_map, map_match_config
from edgebc.simharness.world.roads import RoadNetwork
from edgebc.simharness.world.town import generate_town

TOWN = 3


@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    """A dataset collected under consumer GNSS with the lane camera, one epoch of edgecnn on it, its bundle."""
    from edgebc.bc.augment import AugmentConfig
    from edgebc.bc.train import TrainConfig, train
    from edgebc.export import export_bundle
    from edgebc.simharness.collect import collect

    root = tmp_path_factory.mktemp("ships")
    collect(str(root / "data"), frames=600, town_seeds=[TOWN], workers=1, show_progress=False, noise="consumer",
            localizer="map-matched+lane")
    cfg = TrainConfig(epochs=1, batch_size=64, threads=1, split="random", augment=AugmentConfig(enabled=False))
    train(cfg, root / "data", root / "run", verbose=False)
    export_bundle(root / "run", root / "bundle", parity=root / "data", min_agreement=0.0)
    return root


def _manifest(root) -> dict:
    return json.loads((root / "bundle" / "manifest.json").read_text())


def test_the_bundle_ships_the_filter_its_training_images_were_drawn_under(shipped):
    spec, _ = load_noise("consumer", "map-matched+lane")
    section = _manifest(shipped)["localizer"]
    assert section["method"] == "map-matched+lane" and section["noise"] == "consumer"
    assert MapMatchConfig.from_dict(section["config"]) == map_match_config(spec)
    assert section["config"]["particles"] == 128 and section["config"]["lane_tau_s"] is None  # inf, JSON-safe
    assert "localizer" not in _manifest(shipped)["source"]  # one home: the section

    from edgebc.runtime import load

    matcher, method = bundle_matcher(load(shipped / "bundle"), lane_map(RoadNetwork(generate_town(TOWN))))
    assert method == "map-matched+lane" and matcher.cfg == map_match_config(spec)


def test_a_bundle_trained_on_clean_data_ships_no_filter(toy_bundle):
    from edgebc.runtime import load

    assert "localizer" not in json.loads((toy_bundle / "manifest.json").read_text())
    with pytest.raises(LocalizationError, match="no localizer section"):
        bundle_matcher(load(toy_bundle), lane_map(RoadNetwork(generate_town(TOWN))))


def test_edge_run_drives_under_the_bundles_filter_as_under_the_same_flags(shipped, capsys):
    """``--localizer bundle`` is the section's method and settings under the noise it names: the same episode,
    bit for bit, as the flags that made the data; its results record the settings."""
    outs = {}
    for name, flags in (("bundle", ["--localizer", "bundle"]),
                        ("flags", ["--noise", "consumer", "--localizer", "map-matched+lane"])):
        out = shipped / f"run-{name}"
        assert run_main([str(shipped / "bundle"), "--routes", "1", "--town-seed", str(TOWN), "--workers", "1",
                         "--latency-ms", "0", "--no-plots", "--out", str(out), *flags]) == 0
        outs[name] = json.loads((out / "results.json").read_text())
    assert "with the bundle's map-matcher settings" in capsys.readouterr().out
    ep = {k: [{f: v for f, v in e.items() if "wall" not in f and "timing" not in f} for e in r["episodes"]]
          for k, r in outs.items()}
    assert ep["bundle"] == ep["flags"] and ep["bundle"][0]["steps"] > 50  # a ride, not a refusal at the start
    model = outs["bundle"]["config"]["noise_model"]
    assert model["localizer"] == "map-matched+lane" and model["map_match"] == _manifest(shipped)["localizer"]["config"]
    assert outs["flags"]["config"]["noise_model"]["map_match"] == {}


def test_the_bundles_filter_settings_hold_under_another_noise(shipped):
    """``--noise`` names the receiver; the filter stays the one the bundle ships (a device cannot retune it)."""
    out = shipped / "run-urban"
    assert run_main([str(shipped / "bundle"), "--routes", "1", "--town-seed", str(TOWN), "--workers", "1",
                     "--latency-ms", "0", "--no-plots", "--out", str(out), "--localizer", "bundle",
                     "--noise", "urban-canyon"]) == 0
    model = json.loads((out / "results.json").read_text())["config"]["noise_model"]
    assert model["sigma_m"] == 5.0 and model["map_match"]["sigma_m"] == 2.1


def test_localizer_bundle_without_a_section_or_a_bundle_is_one_line(toy_bundle, tmp_path, capsys):
    for argv in ([str(toy_bundle), "--localizer", "bundle"], ["--expert", "--localizer", "bundle"]):
        assert run_main([*argv, "--routes", "1", "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("edge-run: error:") and "\n" not in err and "Traceback" not in err
        assert "no localizer section" in err or "takes the map matcher a BUNDLE ships" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("change, message", [
    ({"method": "kalman"}, "method"),
    ({"config": {"particles": 3}}, "particles must be in 16..100000"),
    ({"config": {"sigma_m": "wide"}}, "sigma_m must be a finite number"),
    ({"config": {"warp": 1.0}}, "unknown field 'warp'"),
    ({"extra": 1}, "extra"),
])
def test_a_malformed_section_is_refused_in_one_line(shipped, change, message):
    m = _manifest(shipped)
    m["localizer"] = m["localizer"] | change
    with pytest.raises(BundleError, match=message) as e:
        validate_manifest(m, where="B/manifest.json")
    assert "\n" not in str(e.value) and "localizer" in str(e.value)


def test_the_config_round_trips_through_json_and_refuses_bad_values():
    for cfg in (MapMatchConfig(), MapMatchConfig(particles=128, lane_tau_s=30.0, roughen=False)):
        d = json.loads(json.dumps(cfg.to_dict(), allow_nan=False))
        assert MapMatchConfig.from_dict(d) == cfg
    assert math.isinf(MapMatchConfig.from_dict({"lane_tau_s": None}).lane_tau_s)
    for bad, msg in (({"particles": 64.0}, "an integer"), ({"roughen": 1}, "true or false"),
                     ({"sigma_m": math.inf}, "finite"), ({"sigma_m": math.nan}, "finite"),
                     ({"off_lane_prob": 1.5}, r"in \(0, 1\)"), ([1, 2], "table")):
        with pytest.raises(LocalizationError, match=msg) as e:
            MapMatchConfig.from_dict(bad, "X")
        assert str(e.value).startswith("X: ")


def test_a_noise_file_sets_the_filter_and_a_bad_one_is_one_line(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text('format = "edgebc.noise"\nformat_version = 1\nbase = "consumer"\n[map_match]\nparticles = 64\n')
    spec, _ = load_noise(str(good), "map-matched")
    assert map_match_config(spec).particles == 64 and map_match_config(spec).sigma_m == MapMatchConfig().sigma_m
    assert map_match_config(dataclasses.replace(spec, map_match={})).sigma_m == 2.1
    assert len({spec, dataclasses.replace(spec), dataclasses.replace(spec, map_match={})}) == 2  # still hashable
    bad = tmp_path / "bad.toml"
    bad.write_text(good.read_text().replace("64", "3"))
    from edgebc.simharness.errors import SimError

    with pytest.raises(SimError, match="particles must be in 16..100000") as e:
        load_noise(str(bad), "map-matched")
    assert "\n" not in str(e.value)


def test_dagger_aggregates_keep_the_record_only_where_every_part_agrees(shipped, tmp_path):
    """A DAgger round's aggregate of the start data and the round's own (both drawn under the same filter) keeps
    the record, so its retrained bundle ships it too; parts drawn under different filters (or none) keep none."""
    import shutil

    from edgebc.bc.train import _localizer
    from edgebc.dagger.aggregate import aggregate

    rec = json.loads((shipped / "data" / "meta.json").read_text())["perturbations"]["localizer"]
    other = tmp_path / "other"
    shutil.copytree(shipped / "data", other)
    meta = json.loads((other / "meta.json").read_text())
    meta["perturbations"]["localizer"] = rec | {"config": rec["config"] | {"particles": 256}}
    (other / "meta.json").write_text(json.dumps(meta))
    same = aggregate([shipped / "data", shipped / "data"], tmp_path / "same")
    assert _localizer(same) == {"localizer": rec}
    assert _localizer(aggregate([shipped / "data", other], tmp_path / "mixed")) == {}
    meta.pop("perturbations")
    (other / "meta.json").write_text(json.dumps(meta))
    assert _localizer(aggregate([shipped / "data", other], tmp_path / "clean")) == {}


def test_a_noise_sweep_keeps_the_bundles_filter(shipped):
    """``--localizer bundle --sweep noise=...``: each receiver is simulated, the filter stays the one shipped."""
    out = shipped / "sweep"
    assert run_main([str(shipped / "bundle"), "--routes", "1", "--town-seed", str(TOWN), "--workers", "1",
                     "--max-time-s", "2", "--localizer", "bundle", "--sweep", "noise=consumer,urban-canyon",
                     "--out", str(out)]) == 0
    models = {m["noise"]: m["noise_model"] for m in (json.loads(r)["config"]["run"]
                                                      for r in (out / "episodes.jsonl").read_text().splitlines())}
    shipped_config = _manifest(shipped)["localizer"]["config"]
    assert {k: m["sigma_m"] for k, m in models.items()} == {"consumer": 2.1, "urban-canyon": 5.0}
    assert all(m["map_match"] == shipped_config and m["localizer"] == "map-matched+lane" for m in models.values())
