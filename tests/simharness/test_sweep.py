"""edge-sweep on the process backend: a tiny sweep writes its table, plots and records; --resume keeps finished
episodes and runs only the rest; an episode that raises is recorded and the sweep goes on; a bad sweep file or
output folder is one line, exit 2; new axes plug in by registration. Episodes are short (a 5 s time limit), in a
town whose routes start outside its slow zones (at a zone's walking pace, latency changes nothing in 5 s)."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

pytest.importorskip("edgebc.simharness.env")

from edgebc.simharness.judge import sweepspec  # noqa: E402
from edgebc.simharness.judge.sweep import main, run_sweep  # noqa: E402
from edgebc.simharness.judge.sweepspec import Axis, SweepError, load_sweep, register_axis  # noqa: E402
from edgebc.simharness.pool import Backend, run_tasks  # noqa: E402

SWEEP = """
name = "tiny"
policies = ["expert"]
seeds = 2
[suite]
town_seeds = [1001]
routes_per_town = 1
[axes]
latency_ms = [0, 300]
[run]
max_time_s = 5
"""


def write(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def records(out: Path) -> dict[str, dict]:
    """The episode records by key, without their wall-clock timings."""
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    return {r["key"]: {k: v for k, v in r.items() if k != "timing"} for r in rows}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny sweep, run once on two worker processes: 2 latencies x 2 seeds x 1 route."""
    tmp = tmp_path_factory.mktemp("sweep")
    out = tmp / "out"
    res = run_sweep(load_sweep(write(tmp, SWEEP)), out, Backend("process", 2), show_progress=False)
    return tmp, out, res


def test_a_sweep_writes_one_row_per_combination_and_every_record(tiny):
    _, out, res = tiny
    assert (res["episodes"], res["ran"], res["errors"]) == (4, 4, 0)
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [r["latency_ms"] for r in rows] == ["0.0", "300.0"]
    assert all(r["seeds"] == "2" and r["episodes"] == "2" for r in rows)
    # the axis reaches the episodes: the route that brakes within 5 s brakes for it from further out at 300 ms,
    # where its stop is planned with the latency (a route that only accelerates covers the same ground either way)
    recs = list(records(out).values())
    dist = {lat: [r["episode"]["distance_m"] for r in recs if r["axes"]["latency_ms"] == lat] for lat in (0.0, 300.0)}
    assert all(d > 0 for d in dist[0.0]) and dist[0.0] != dist[300.0]
    assert {r["seed"] for r in recs} == {0, 1}
    # seed replicates draw other routes in the same town
    assert len({r["episode"]["route_index"] for r in recs}) == 2
    assert "driving score" in (out / "results.md").read_text() and (out / "plots" / "latency_ms.png").stat().st_size
    marker = json.loads((out / "sweep.json").read_text())
    assert marker["format"] == "edgebc.sweep_output" and marker["episodes"] == 4


def test_resume_keeps_finished_episodes_and_runs_the_rest(tiny):
    tmp, out, _ = tiny
    full = records(out)
    lines = (out / "episodes.jsonl").read_text().splitlines(keepends=True)
    # a crash mid-sweep: two episodes were written, a third was cut off mid-line
    (out / "episodes.jsonl").write_text("".join(lines[:2]) + lines[2][:40])
    res = run_sweep(load_sweep(tmp / "sweep.toml"), out, Backend("process", 1), resume=True, show_progress=False)
    assert (res["skipped"], res["ran"]) == (2, 2)
    assert records(out) == full  # the resumed sweep's records are those of the uninterrupted one
    res = run_sweep(load_sweep(tmp / "sweep.toml"), out, Backend("process", 1), resume=True, show_progress=False)
    assert (res["skipped"], res["ran"]) == (4, 0)


def test_an_episode_that_raises_is_recorded_and_the_sweep_goes_on(tmp_path):
    # an axis registered by a test, the way later axes plug in: physics at 5 Hz is below the 10 Hz control rate,
    # which the env refuses, so those episodes raise inside the worker
    register_axis(Axis("physics_hz", float, lambda plan, v: plan.env.update(physics_hz=v), "physics rate"))
    try:
        spec = SWEEP.replace("seeds = 2", "seeds = 1").replace("latency_ms = [0, 300]", "physics_hz = [120, 5]")
        res = run_sweep(load_sweep(write(tmp_path, spec)), tmp_path / "out", Backend("process", 1),
                        show_progress=False)
    finally:
        sweepspec.AXES.pop("physics_hz")
    assert (res["episodes"], res["ran"], res["errors"]) == (2, 2, 1)
    recs = {r["axes"]["physics_hz"]: r for r in records(tmp_path / "out").values()}
    assert "episode" in recs[120.0] and "error" not in recs[120.0]
    assert recs[5.0]["error"].startswith("SimError:") and "physics_hz" in recs[5.0]["error"]
    rows = {r["physics_hz"]: r for r in csv.DictReader((tmp_path / "out" / "results.csv").open())}
    assert rows["5.0"]["errors"] == "1" and rows["5.0"]["episodes"] == "0" and rows["120.0"]["episodes"] == "1"


@pytest.mark.parametrize("text, key", [
    ('policies = ["expert"]\n[axes]\nlatency_ms = [0, -5]\n', "axes.latency_ms[1]"),
    ('policies = ["expert"]\n[axes]\nlatncy_ms = [0]\n', "axes: object contains unknown field `latncy_ms`"),
    ('policies = ["expert"]\n[axes]\ntown_scale = ["huge"]\n', "axes.town_scale[0]"),
    ('policies = ["expert"]\n[suite]\nroutes_per_town = 0\n', "suite.routes_per_town"),
    ('policies = ["expert"]\nseeds = "many"\n', "seeds"),
    ('[axes]\nlatency_ms = [0]\n', "policies"),
    ('policies = ["no/such/bundle"]\n', "policies[0]"),
    ('policies = ["expert"\n', "not valid TOML"),
])
def test_a_bad_sweep_file_is_one_line_naming_the_key(tmp_path, capsys, text, key):
    rc = main([str(write(tmp_path, text)), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("edge-sweep: error:") and "\n" not in err and "Traceback" not in err
    assert key in err
    assert not (tmp_path / "out").exists()


def test_out_never_deletes_what_a_user_made(tmp_path, capsys, tiny):
    spec = write(tmp_path, SWEEP)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    assert main([str(spec), "--out", str(mine)]) == 2
    assert "not an edge-sweep output" in capsys.readouterr().err
    assert (mine / "notes.txt").read_text() == "keep me" and sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    _, out, _ = tiny
    before = (out / "episodes.jsonl").read_bytes()
    assert main([str(spec), "--out", str(out)]) == 2  # an earlier sweep is kept unless --resume continues it
    assert "--resume" in capsys.readouterr().err and (out / "episodes.jsonl").read_bytes() == before


def _square(worker, x):
    if x == 3:
        raise ValueError("three")
    return x * x + worker.state


def _init(arg, files):
    return arg


@pytest.mark.parametrize("workers", [1, 2])
def test_the_pool_yields_in_task_order_and_records_errors(workers):
    outs = list(run_tasks(_square, range(6), Backend("process", workers), init=_init, init_arg=100,
                          errors="record"))
    assert [o.index for o in outs] == list(range(6))
    assert [o.value for o in outs] == [100, 101, 104, None, 116, 125]
    assert outs[3].error == "ValueError: three"
    with pytest.raises(ValueError, match="three"):
        list(run_tasks(_square, range(6), Backend("process", workers), init=_init, init_arg=0))


def test_a_sweep_spec_names_its_axes_and_rejects_towns_on_a_pinned_suite(tmp_path):
    from edgebc.simharness.judge.suite import default_suite

    default_suite(2).save(tmp_path / "suite.json")
    with pytest.raises(SweepError, match="axes.town_seed"):
        load_sweep(write(tmp_path, 'policies = ["expert"]\n[suite]\nfile = "suite.json"\n[axes]\ntown_seed = [1]\n'))
    s = load_sweep(write(tmp_path, 'policies = ["expert"]\nseeds = 2\n[suite]\nfile = "suite.json"\n'))
    (c0, _), (c1, _) = s.cases({}, 0), s.cases({}, 1)
    assert [c.seed for c in c0] == [1000000, 1000001] and [c.start for c in c0] == [c.start for c in c1]
    assert [c.seed for c in c1] != [c.seed for c in c0]


def test_a_ray_address_with_the_process_backend_is_one_line(tmp_path, capsys):
    rc = main([str(write(tmp_path, SWEEP)), "--backend", "process", "--ray-address", "auto"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err == "edge-sweep: error: --ray-address needs --backend ray"


def test_fresh_starts_an_earlier_sweep_over_and_keeps_other_files(tmp_path):
    spec = write(tmp_path, SWEEP.replace("seeds = 2", "seeds = 1").replace("[0, 300]", "[0]"))
    out = tmp_path / "out"
    run_sweep(load_sweep(spec), out, Backend("process", 1), show_progress=False)
    (out / "notes.txt").write_text("mine")
    first = records(out)
    res = run_sweep(load_sweep(spec), out, Backend("process", 1), fresh=True, show_progress=False)
    assert (res["skipped"], res["ran"]) == (0, 1) and records(out) == first
    assert (out / "notes.txt").read_text() == "mine"
