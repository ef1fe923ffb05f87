"""bench.trace_episode: an episode traced again from its results.json is the episode the judge scored (same steps,
same end); a bad results file or episode id is one line, exit 2; --json never replaces a file it did not write."""
from __future__ import annotations

import json

import pytest

pytest.importorskip("edgebc.simharness.env")

from bench.trace_episode import main  # noqa: E402
from edgebc.simharness.judge.evaluate import main as edge_run  # noqa: E402


@pytest.fixture(scope="module")
def judged(tmp_path_factory):
    """The perceived rule driving one crosswalk episode among light traffic to its end, judged by edge-run."""
    out = tmp_path_factory.mktemp("trace") / "run"
    rc = edge_run(["--expert", "--expert-sees", "tracks-held", "--routes", "1", "--scenario", "pedestrian_crossing",
                   "--traffic", "light", "--no-plots", "--workers", "1", "--out", str(out)])
    assert rc == 0
    return json.loads((out / "results.json").read_text()), out / "results.json"


def test_the_traced_episode_is_the_judged_one(judged, tmp_path):
    res, path = judged
    ep = res["episodes"][0]
    assert main([str(path), ep["id"], "--json", str(tmp_path / "trace.json")]) == 0
    tr = json.loads((tmp_path / "trace.json").read_text())
    assert tr["format"] == "edgebc.episode-trace" and tr["episode"] == ep["id"]
    # it ends where the judge ended it: at its first collision, or at the same step with the same ending (the
    # privileged expert, a different driver, ends this route some 600 steps sooner)
    if ep["collisions"]:
        assert tr["end"]["collisions"] and tr["end"]["t"] == pytest.approx(ep["collisions"][0]["t"])
    else:
        assert (len(tr["steps"]), tr["end"]["termination"]) == (ep["steps"], ep["termination"])
    # the rule on the tracks is this run's driver: its traced own action is the command (no hold, no filter)
    assert all(r["own"] == r["command"] for r in tr["steps"])
    assert any(r["walker_m"] is not None for r in tr["steps"])  # the scenario's walker is in the trace


def test_bad_input_is_one_line_and_exit_2(judged, tmp_path, capsys):
    _, path = judged
    assert main([str(tmp_path / "missing.json"), "x"]) == 2
    (tmp_path / "other.json").write_text('{"rows": []}')
    assert main([str(tmp_path / "other.json"), "x"]) == 2
    assert main([str(path), "no-such-episode"]) == 2
    # --json onto a file it did not write, or onto its own input, is refused before any work, the file intact
    (tmp_path / "notes.json").write_text('{"mine": 1}')
    assert main([str(path), "x", "--json", str(tmp_path / "notes.json")]) == 2
    assert (tmp_path / "notes.json").read_text() == '{"mine": 1}'
    assert main([str(path), "x", "--json", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 5 and all(line.startswith("trace_episode: ") for line in err)


def test_the_table_shows_the_collided_actor_true_and_tracked_and_a_dash_where_it_was_not_tracked():
    from bench.trace_episode import table

    step = {"t": 10.0, "speed": 1.0, "s": 5.0, "own": 3, "p_stop": 0.9, "command": 3, "expert": 3, "rule_on_tracks": 0,
            "walker_m": None, "walker_id": None, "walker_track_m": None}
    tr = {"episode": "x", "end": {"t": 10.2, "termination": "goal", "collisions": [{"actor": 4}]},
          "steps": [step | {"hit_id": 4, "hit_m": 6.25, "hit_speed": 8.0, "hit_track_m": None},
                    step | {"t": 10.1, "hit_id": 4, "hit_m": 5.4, "hit_speed": 8.1, "hit_track_m": 5.6}]}
    lines = table(tr, 8.0).splitlines()
    assert "hit actor 4" in lines[1]
    assert lines[2].split()[-3:] == ["6.2", "8.0", "-"] and lines[3].split()[-3:] == ["5.4", "8.1", "5.6"]
    plain = {"episode": "x", "end": {}, "steps": [step]}  # no collision: the walker columns alone
    assert "hit actor" not in table(plain, 8.0)
