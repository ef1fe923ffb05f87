"""The Ray backend against a private 2-CPU cluster started here (``ray start --head`` on free ports, stopped after):
edge-run's results.json and a sweep's records are identical to the process backend's apart from timings, bundles
reach the workers through the object store, and a task whose worker dies is retried with the same input."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("edgebc.simharness.env")
pytest.importorskip("ray", reason="the Ray backend needs the ray extra: pip install 'edgebc[ray]'")

from edgebc.simharness.judge.evaluate import RunConfig, evaluate  # noqa: E402
from edgebc.simharness.judge.suite import default_suite  # noqa: E402
from edgebc.simharness.judge.sweep import run_sweep  # noqa: E402
from edgebc.simharness.judge.sweepspec import load_sweep  # noqa: E402
from edgebc.simharness.pool import Backend, run_tasks  # noqa: E402
from edgebc.testing.raycluster import die_once, folder_state, ray_cluster  # noqa: E402


@pytest.fixture(scope="module")
def cluster():
    with ray_cluster(num_cpus=2) as address:
        yield address


def without_timing(results: dict) -> str:
    return json.dumps({k: v for k, v in results.items() if k != "timing"}, indent=2)


def test_edge_run_results_are_identical_on_ray(tmp_path, cluster, toy_bundle):
    suite = default_suite(routes=3, routes_per_town=3)
    cfg = RunConfig(bundle=str(toy_bundle), latency_ms=50.0, max_time_s=3.0, plots=True)
    local = evaluate(suite, cfg, tmp_path / "process", workers=2)
    remote = evaluate(suite, cfg, tmp_path / "ray", workers=2, backend=Backend("ray", 2, cluster))
    assert remote["timing"]["backend"] == "ray" and local["timing"]["backend"] == "process"
    a = json.loads((tmp_path / "process" / "results.json").read_text())
    b = json.loads((tmp_path / "ray" / "results.json").read_text())
    assert without_timing(a) == without_timing(b)
    # maps drawn on the Ray workers come back to the caller's output folder
    assert sorted(p.name for p in (tmp_path / "ray" / "maps").iterdir()) == [f"{c.id}.png" for c in suite.cases]


def test_a_sweep_gives_identical_records_on_ray(tmp_path, cluster, toy_bundle):
    spec = tmp_path / "sweep.toml"
    spec.write_text(f"""
policies = ["expert", "{toy_bundle}"]
[suite]
routes_per_town = 1
[axes]
latency_ms = [0, 200]
[run]
max_time_s = 3
""")
    sweep = load_sweep(spec)
    run_sweep(sweep, tmp_path / "process", Backend("process", 2), show_progress=False)
    res = run_sweep(sweep, tmp_path / "ray", Backend("ray", 2, cluster), show_progress=False)
    assert (res["episodes"], res["errors"]) == (4, 0)

    def recs(out: Path) -> dict:
        lines = (out / "episodes.jsonl").read_text().splitlines()
        return {r["key"]: {k: v for k, v in r.items() if k != "timing"} for r in map(json.loads, lines)}

    assert recs(tmp_path / "process") == recs(tmp_path / "ray")
    assert (tmp_path / "process" / "results.csv").read_text() == (tmp_path / "ray" / "results.csv").read_text()


def test_a_worker_that_dies_is_retried_with_the_same_task(tmp_path, cluster):
    outs = list(run_tasks(die_once, range(3), Backend("ray", 2, cluster), init=folder_state, init_arg=str(tmp_path),
                          errors="record"))
    assert [(o.value, o.error) for o in outs] == [(0, None), (10, None), (20, None)]
    assert (tmp_path / "died-1").exists()  # it did die once
