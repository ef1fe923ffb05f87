"""Route suites: the default one is rich in controlled junctions, layout files travel with the suite
file, and --town-seed alone decides the routes in a layout."""
from __future__ import annotations

import json

import pytest

pytest.importorskip("edgebc.simharness.env")

from edgebc.simharness.env import DrivingEnv  # noqa: E402
from edgebc.simharness.judge.evaluate import build_parser  # noqa: E402
from edgebc.simharness.judge.evaluate import main as edge_run  # noqa: E402
from edgebc.simharness.judge.suite import Suite, default_suite, make_env  # noqa: E402
from edgebc.simharness.world.town import generate_town  # noqa: E402


def test_default_suite_meets_one_controlled_approach_per_half_km():
    a = build_parser().parse_args(["--expert"])  # edge-run's defaults: routes, towns, control mix
    suite = default_suite(a.routes, a.town_seed, a.routes_per_town, town_scale=a.town_scale, controls=a.controls)
    km = controlled = 0.0
    env = make_env(suite.cases[0])
    try:
        for c in suite.cases:
            assert c.town_key == suite.cases[0].town_key  # the default run is one town's ten routes
            route = env.route_for_index(c.route_index)
            km += route.length_m / 1000
            controlled += sum(s.kind in ("light", "stop_sign") for s in route.stops)
            assert c.controls == {"lights": 0.4, "stop": 0.2, "all_way": 0.3}
    finally:
        env.close()
    assert controlled / km >= 2.0, (controlled, km)  # at least one per 0.5 km


def test_suite_saved_from_another_folder_reloads(tmp_path, monkeypatch):
    (tmp_path / "work").mkdir()
    generate_town(3, obstacles=0).save(tmp_path / "work" / "town.json")
    monkeypatch.chdir(tmp_path / "work")
    suite_file = tmp_path / "suites" / "s.json"
    assert edge_run(["--town", "town.json", "--routes", "2", "--save-suite", str(suite_file)]) == 0
    saved = json.loads(suite_file.read_text())
    assert {e["town_file"] for e in saved["episodes"]} == {"../work/town.json"}  # relative to the suite file
    monkeypatch.chdir(tmp_path)
    back = Suite.load("suites/s.json")
    assert back.cases[0].town_file == str(tmp_path / "work" / "town.json")
    env = make_env(back.cases[0])
    env.close()


def test_town_seed_alone_picks_the_routes_in_a_layout(tmp_path):
    layout = generate_town(3, obstacles=0)
    other = type(layout)(*(getattr(layout, f) for f in ("nodes", "roads", "traffic_lights", "stop_signs",
                                                         "obstacles", "buildings", "sidewalk_m")),
                         params=dict(layout.params, seed=77))
    a, b = layout.save(tmp_path / "a.json"), other.save(tmp_path / "b.json")
    routes = {}
    for name, path, seed in (("a", a, 1000), ("b", b, 1000), ("a2", a, 1001)):
        with DrivingEnv(path, town_seed=seed) as env:
            routes[name] = [tuple(env.route_for_index(k).start) for k in range(3)]
    assert routes["a"] == routes["b"]  # the layout's params.seed does not enter
    assert routes["a"] != routes["a2"]  # --town-seed does
    ids = [c.id for c in default_suite(3, 1001, town_file=str(a)).cases]
    assert ids == ["t1001-r00", "t1001-r01", "t1001-r02"]
