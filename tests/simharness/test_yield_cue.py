"""The yield cue: with ``oracle`` the stop disc marks actor stops (a planner with perfect perception); with
``perceived`` it marks only the map's stops, so a policy that reads nothing but the disc runs a walker down,
and files written before the field read as ``oracle``."""
from __future__ import annotations

import dataclasses
import functools
import json

import numpy as np

from edgebc.runtime.actions import Action
from edgebc.runtime.imagespec import STOP_VALUE, TRACK_RANGE, ImageSpec
from edgebc.simharness.drivers.expert import label_from_image
from edgebc.simharness.env import DrivingEnv
from edgebc.simharness.judge.suite import Suite, default_suite, make_env
from edgebc.simharness.world.perception import PERCEPTION_PRESETS
from edgebc.simharness.world.scooter import scooter_preset
from edgebc.simharness.world.town import generate_town, t_junction

JAYWALK_TOWN, JAYWALK_ROUTE = 0, 0  # the jaywalker's place lies 30 m along this route


def _drive(cue, driver, steps=110, **kw):
    # The earlier 6 m/s^2 scooter (``sport``): this walker steps out 0.9 s before contact, which no rider-limited
    # 3 m/s^2 stop from 20 km/h survives, so on the default scooter the oracle expert hits it too (a finding of
    # its own, in bench/results). These tests are about what the disc shows, so they drive the scooter that can
    # stop for it.
    kw.setdefault("scooter", scooter_preset("sport"))
    env = DrivingEnv(generate_town(JAYWALK_TOWN), town_seed=JAYWALK_TOWN, scenario="jaywalker", yield_cue=cue, **kw)
    obs, info = env.reset(seed=1, options={"route_index": JAYWALK_ROUTE})
    frames = []
    for _ in range(steps):
        a = driver(obs, env)
        obs, _, term, trunc, info = env.step(a)
        frames.append((obs, info, env.state.map_stop))
        if term or trunc:
            break
    env.close()
    return frames


def _expert(obs, env):
    return env.expert_action()


def _disc_reader(obs, env):
    """Stops exactly when the image shows a disc, else steers along the drawn path: the policy an oracle
    disc makes perfect."""
    a = label_from_image(obs, env.renderer)
    return Action.FORWARD if a is None else a


def test_perceived_mode_draws_no_disc_for_an_actor_stop_and_the_label_still_stops():
    oracle, perceived = _drive("oracle", _expert), _drive("perceived", _expert, image_spec=ImageSpec(tracks=True))
    actor = [k for k, (_, info, map_stop) in enumerate(oracle) if info["stop"] == "actor" and map_stop is None]
    assert actor  # the expert yields to the jaywalker
    for k in actor:  # the same states in both modes: the expert's actions come from the true state either way
        assert perceived[k][1]["stop"] == "actor" and perceived[k][1]["expert_action"] == Action.STOP
        assert (oracle[k][0] == STOP_VALUE).any()
        assert not (perceived[k][0] == STOP_VALUE).any()
    layer = [((img >= TRACK_RANGE[0]) & (img <= TRACK_RANGE[1])).any() for img, _, _ in (perceived[k] for k in actor)]
    assert any(layer)  # the walker it yields to is in the image as a track


def test_perceived_mode_keeps_the_disc_for_a_stop_sign():
    env = DrivingEnv(t_junction("stop_sign"), yield_cue="perceived", traffic="walkers=0.01")
    obs, info = env.reset(seed=0, options={"route": ((-40.0, -1.75), (40.0, -1.75))})
    seen = []
    for _ in range(150):
        obs, _, term, trunc, info = env.step(env.expert_action())
        if info["stop"] == "stop_sign":
            seen.append((obs == STOP_VALUE).any())
        if term or trunc:
            break
    env.close()
    assert seen and all(seen)


CROSSING_TOWN, CROSSING_ROUTE = 0, 2  # a crosswalk on this route, its walker timed to meet the scooter


def _disc_ignorer(obs, env):
    """Steers along the drawn path and never stops, disc or no disc."""
    a = _disc_reader(obs, env)
    return Action.FORWARD if a == Action.STOP else a


@functools.lru_cache(maxsize=None)  # two tests read the same drive; each one costs seconds
def _walker_hits(cue, driver=_disc_reader, **kw):
    """The at-fault walker contacts of ``driver`` on the crosswalk route (none: it stopped for the walker)."""
    env = DrivingEnv(generate_town(CROSSING_TOWN), town_seed=CROSSING_TOWN, scenario="pedestrian_crossing",
                     yield_cue=cue, **kw)
    obs, info = env.reset(seed=1, options={"route_index": CROSSING_ROUTE})
    out = []
    for _ in range(200):
        obs, _, term, trunc, info = env.step(driver(obs, env))
        out += [e for e in info["events"] if e["kind"] == "collision" and e["with"] == "pedestrian" and e["at_fault"]]
        if term or trunc or out:
            break
    env.close()
    assert info["scenario_status"] == "triggered"
    return tuple(out)


def test_a_disc_reading_driver_stops_for_a_crossing_walker_in_oracle_mode_and_hits_it_when_perceived():
    # The jaywalker no longer serves: past the parked car it steps out from, the controller slows to 10 km/h
    # (planner.CAUTION_SPEED) and the walker is across before the scooter arrives, whoever drives.
    assert not _walker_hits("oracle")
    assert _walker_hits("perceived")


def test_a_collision_records_how_long_the_sensor_had_tracked_the_actor():
    # In plain view: the camera had tracked this walker for seconds (the driver was warned and ran it down) ...
    assert _walker_hits("perceived")[0]["tracked_s"] >= 1.0
    # ... a sensor that sees 0.2 m never reported it (the driver could not have been warned) ...
    blind = dataclasses.replace(PERCEPTION_PRESETS["camera"], range_m=0.2)
    assert _walker_hits("perceived", perception=blind)[0]["tracked_s"] == 0.0
    # ... and without a perception model (the oracle world) there is nothing to say.
    hit = _walker_hits("oracle", driver=_disc_ignorer)
    assert hit and "tracked_s" not in hit[0]


def test_specs_suites_and_datasets_written_before_the_cue_read_as_oracle(tmp_path):
    old = {"height": 64, "width": 64, "view": "camera", "n_waypoints": 10, "dtype": "uint8", "background": 0,
           "path_value": 255, "stop_value": 128}
    spec = ImageSpec.from_dict(old)
    assert spec.yield_cue == "oracle" and not spec.tracks
    assert spec.to_dict() == old  # and an oracle spec is written exactly as before
    suite = tmp_path / "old.json"
    suite.write_text(json.dumps({"format": "edgebc.suite", "format_version": 1, "name": "old", "episodes": [
        {"id": "a", "town_seed": 1000, "route_index": 0, "seed": 1, "scenario": "jaywalker"}]}))
    case = Suite.load(suite).cases[0]
    assert case.yield_cue is None
    with make_env(case) as env:
        assert env.yield_cue == "oracle" and env.image_spec.yield_cue == "oracle" and env.perception is None
    new = default_suite(1, scenarios="jaywalker")
    assert new.cases[0].yield_cue == "perceived" and new.cases[0].perception["fov_deg"] == 120.0
    assert default_suite(1).cases[0].yield_cue is None  # no actors: nothing to yield to
    from edgebc.bc.train import _image_spec

    class _Old:  # a dataset whose meta.json carries the old spec
        images = np.zeros((1, 64, 64), np.uint8)
        meta = {"image_spec": old}

    assert _image_spec(_Old()).yield_cue == "oracle"


def test_a_bundle_without_the_field_loads_as_oracle(tmp_path):
    from edgebc.runtime import load
    from testing.toybundle import write_toy_bundle

    policy = load(write_toy_bundle(tmp_path / "b"))
    assert policy.spec.yield_cue == "oracle" and not policy.spec.tracks


def test_a_sweep_axis_varies_the_cue_over_one_suite():
    from edgebc.simharness.judge.sweepspec import AXES, EpisodePlan

    plan = EpisodePlan()
    AXES["yield_cue"].apply(plan, "perceived")
    AXES["perception"].apply(plan, "degraded")
    case = Suite.from_dict({"format": "edgebc.suite", "format_version": 1, "episodes": [
        {"id": "a", "town_seed": 1000, "scenario": "jaywalker"}]}).cases[0]
    with make_env(case, **plan.env) as env:  # the axis overrides what the (old, oracle) case says
        assert env.yield_cue == "perceived" and env.perception.spec.range_m == 15.0


def test_a_scooter_standing_in_a_junction_does_not_keep_a_car_waiting_for_good():
    """The standoff: the scooter stands inside a junction (its claim holds crossing cars at the entry) and waits,
    for a car or anything else; a car held by that claim must get through, or each may wait for the other."""
    from edgebc.simharness.env import CLAIM_LAPSE_S
    from edgebc.simharness.world.actors import route_junctions
    from edgebc.simharness.world.vehicles import IDMParams

    with DrivingEnv(t_junction(), traffic="walkers=0.01") as env:
        env.reset(seed=0, options={"route": ((-40.0, -1.75), (1.75, 35.0))})  # east along the bar, left into the stem
        (_, s_in, _), = route_junctions(env.net, env.route)
        west = next(ln for ln in env.net.lanes if ln.road == 1 and ln.to_node == 1)  # westbound, crossing its turn
        con = min(sorted(env.net.graph.successors(west.id)),
                  key=lambda c: env.net.segments[next(iter(env.net.graph.successors(c)))].points[-1][0])
        car = None
        while env.state.s + env.scooter_spec.deck_length / 2 < s_in + 2.0:  # into the junction
            if car is None and env.state.s + env.scooter_spec.deck_length / 2 > s_in - 10.0:
                car = env.traffic.add_vehicle([west.id, con, next(iter(env.net.graph.successors(con)))],
                                              west.length - 12.0, 7.0, IDMParams(8.0))
            env.step(Action.FORWARD)
        xs, held = [], []
        for _ in range(120):  # then it stands there 12 s
            info = env.step(Action.STOP)[4]
            me = next(a for a in info["actors"] if a["id"] == car.id) if not car.hidden else None
            xs.append(me["x"] if me else -99.0)
            held.append(bool(env.traffic.scooter_claims))
        assert min(xs) < 0.0  # the car drove through the junction past the standing scooter
        assert held[0] and not held[-1]  # which held the junction at first, then gave its claim up
        moved_at = next(k for k, x in enumerate(xs) if x < xs[0] - 1.0)
        assert moved_at * 0.1 >= CLAIM_LAPSE_S - 0.2  # the car waited while the claim stood
        assert not [e for e in info["events"] if e["kind"] == "collision"]


def test_a_perceived_collection_records_the_cue_the_layer_and_which_labels_the_image_cannot_explain(tmp_path):
    import csv

    from edgebc.simharness.collect import main

    out = tmp_path / "ds"
    assert main(["--out", str(out), "--frames", "600", "--workers", "1", "--controls", "all",
                 "--traffic", "busy"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["image_spec"]["yield_cue"] == "perceived" and meta["image_spec"]["tracks"] is True  # the defaults
    assert meta["perception"]["name"] == "camera" and "no function of the image" in meta["labels"]
    rows = list(csv.DictReader((out / "labels.csv").open()))
    kinds = {r["label_stop"] for r in rows}
    # 600 frames: an actor stop and a map stop (150 frames held one actor stop frame or none, as the tracks fell)
    assert kinds <= {"", "light", "stop_sign", "actor"} and "actor" in kinds and kinds & {"light", "stop_sign"}
    for r in rows:  # every non-actor stop label still has its disc; actor stops never do
        if r["stop"] == "1" and r["label_stop"] in ("light", "stop_sign", "actor"):
            import cv2

            img = cv2.imread(str(out / r["file"]), cv2.IMREAD_UNCHANGED)
            assert (img == STOP_VALUE).any() == (r["label_stop"] != "actor")


def test_the_trail_reaches_as_far_as_its_spec_says_and_a_spec_without_the_field_keeps_the_first_one():
    import pytest

    from edgebc.runtime.imagespec import LEGACY_TRACK_HORIZON_S, TRACK_HORIZON_S
    from edgebc.simharness.world.perception import Track
    from edgebc.simharness.world.render import PathRenderer

    first = ImageSpec.from_dict({"height": 64, "width": 64, "tracks": True, "yield_cue": "perceived"})
    assert first.track_horizon_s == LEGACY_TRACK_HORIZON_S  # a bundle trained on the 1.2 s trail sees it still
    new = ImageSpec(tracks=True, yield_cue="perceived")
    assert new.track_horizon_s == TRACK_HORIZON_S and ImageSpec.from_dict(new.to_dict()) == new
    assert "track_horizon_s" not in ImageSpec().to_dict()  # meaningless without the layer: never written
    assert ImageSpec.from_dict({"height": 64, "width": 64}) == ImageSpec()  # nor does it tell such specs apart
    with pytest.raises(ValueError, match="track_horizon_s"):
        ImageSpec.from_dict({"tracks": True, "track_horizon_s": 60})
    # a walker 6 m ahead and 3 m to the right, crossing toward the path at 1.25 m/s
    walker = Track(0, "pedestrian", 6.0, -3.0, vx=0.0, vy=1.25)
    route = np.array([[0.0, 0.0], [15.0, 0.0]])

    def reach(spec):  # pixels of the tracks layer
        img = PathRenderer(spec).render_path(0.0, 0.0, 0.0, route, tracks=[walker])
        return int(((img >= TRACK_RANGE[0]) & (img <= TRACK_RANGE[1])).sum())

    assert reach(new) > reach(first)  # the longer trail covers more of the road ahead


def test_a_relative_trail_shows_the_scooter_closing_on_a_standing_car_and_an_absolute_one_does_not():
    """One absolute frame draws a car standing 16 m ahead alike whether the scooter stands or closes on it at
    2.8 m/s; a relative trail reaches from the car towards the scooter by its own run, and not at all standing."""
    import pytest

    from edgebc.simharness.world.perception import Track
    from edgebc.simharness.world.render import PathRenderer

    car = Track(0, "vehicle", 16.0, 0.0, yaw=0.0, length=4.0, width=1.8)
    route = np.array([[0.0, 0.0], [30.0, 0.0]])

    def nearest_track_row(spec, speed):  # the bottom-most image row the tracks layer reaches (nearer: larger)
        img = PathRenderer(spec).render_path(0.0, 0.0, 0.0, route, tracks=[car], speed=speed)
        rows = np.nonzero(((img >= TRACK_RANGE[0]) & (img <= TRACK_RANGE[1])).any(axis=1))[0]
        return int(rows.max())

    absolute = ImageSpec(tracks=True, yield_cue="perceived")
    relative = ImageSpec(tracks=True, yield_cue="perceived", track_motion="relative")
    assert nearest_track_row(absolute, 0.0) == nearest_track_row(absolute, 2.8)
    assert nearest_track_row(relative, 0.0) == nearest_track_row(absolute, 0.0)  # standing: the same frame
    assert nearest_track_row(relative, 2.8) > nearest_track_row(relative, 0.0) + 3  # closing: reaches nearer
    # the spec records it; a spec without the field (every bundle before it) is absolute
    assert ImageSpec.from_dict(relative.to_dict()) == relative and relative.to_dict()["track_motion"] == "relative"
    assert "track_motion" not in absolute.to_dict()
    assert ImageSpec.from_dict({"height": 64, "width": 64, "tracks": True}).track_motion == "absolute"
    assert ImageSpec(track_motion="relative").track_motion == "absolute"  # without the layer it means nothing
    with pytest.raises(ValueError, match="track_motion"):
        ImageSpec(tracks=True, track_motion="sideways")
    with pytest.raises(ValueError, match="track_motion"):
        ImageSpec.from_dict({"tracks": True, "track_motion": "sideways"})


def test_edge_collect_records_a_relative_trail_and_refuses_one_without_the_layer(tmp_path, capsys):
    from edgebc.simharness.collect import main

    out = tmp_path / "ds"
    assert main(["--out", str(out), "--frames", "20", "--workers", "1", "--traffic", "light",
                 "--track-motion", "relative"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["image_spec"]["track_motion"] == "relative" and meta["image_spec"]["tracks"] is True
    assert main(["--out", str(tmp_path / "no"), "--frames", "20", "--workers", "1", "--traffic", "light",
                 "--no-tracks", "--track-motion", "relative"]) != 0
    assert "--track-motion" in capsys.readouterr().err
    assert not (tmp_path / "no").exists()


def test_the_env_draws_a_relative_trail_from_the_scooter_s_own_speed():
    """The same drive (the expert on the true state) seen through an absolute and a relative spec: the frames
    agree wherever no track is drawn or the scooter stands, and differ where it moves past a track."""
    frames = {}
    for motion in ("absolute", "relative"):
        spec = ImageSpec(tracks=True, yield_cue="perceived", track_motion=motion)
        env = DrivingEnv(generate_town(JAYWALK_TOWN), town_seed=JAYWALK_TOWN, scenario="jaywalker",
                         yield_cue="perceived", image_spec=spec)
        obs, _ = env.reset(seed=1, options={"route_index": JAYWALK_ROUTE})
        out = []
        for _ in range(110):
            obs, _, term, trunc, _ = env.step(env.expert_action())
            out.append((obs, env.state.speed, bool(env.perception.reported)))
            if term or trunc:
                break
        frames[motion] = out
    assert len(frames["absolute"]) == len(frames["relative"])
    differ = 0
    for (a, speed, tracked), (r, speed_r, _) in zip(frames["absolute"], frames["relative"]):
        assert speed == speed_r  # the drive is the same
        if not tracked or speed < 1e-6:
            assert np.array_equal(a, r)
        else:
            differ += not np.array_equal(a, r)
    assert differ > 5
