"""Files a user or an attacker hands edgebc are bounded and finite, one-file outputs obey the --out rule, and
replacing an output keeps what a user added to it."""
from __future__ import annotations

import json
import shutil

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edgebc.runtime import versioned
from edgebc.runtime.errors import BundleError, EdgeBCError, ProfileError
from edgebc.runtime.outputs import FileKind, OutputError, check_output_file


@pytest.mark.parametrize("text, key", [
    (b'{"a": {"b": [1, NaN]}}', "a.b[1]: NaN is not a finite number"),
    (b'{"a": 1e999}', "a: inf is not a finite number"),
    (b'{"a": -Infinity}', "a: -Infinity is not a finite number"),
    (b'{"n": ' + b"7" * 5000 + b"}", "n: an integer of more than 20 digits"),
    (b'{"a": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "nests deeper than 64 levels"),
    (b'{"a": ' + b"[" * 70 + b"]" * 70 + b"}", "nests deeper than 64 levels"),
])
def test_a_json_settings_file_is_bounded_naming_the_key(text, key):
    with pytest.raises(BundleError, match="f.json") as e:
        versioned.parse_object(text, "f.json", error=BundleError, fix="fix it")
    assert key in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("text, key", [
    ("a = nan", "a: nan is not a finite number"),
    ("[t]\nb = [1.0, inf]", "t.b[1]: inf is not a finite number"),
    ("a = " + "9" * 5000, "more than 20 digits"),
    ("a = " + "[" * 100_000 + "]" * 100_000, "nests deeper than 64 levels"),
])
def test_a_toml_settings_file_is_bounded_naming_the_key(text, key):
    with pytest.raises(ProfileError) as e:
        versioned.parse_toml(text, "f.toml", error=ProfileError, fix="fix it")
    assert key in str(e.value) and "\n" not in str(e.value)


def test_a_profile_with_an_infinite_control_rate_is_one_line(tmp_path):
    from importlib import resources

    from edgebc.runtime.device import parse_profile

    text = (resources.files("edgebc.profiles") / "jetson-nano.toml").read_text()
    assert "control_rate_hz" in text
    def with_rate(value: str) -> str:
        return "\n".join(f"control_rate_hz = {value}" if ln.strip().startswith("control_rate_hz") else ln
                         for ln in text.splitlines())

    with pytest.raises(ProfileError, match="control_rate_hz: inf is not a finite number"):
        parse_profile(with_rate("inf"), "p.toml")
    with pytest.raises(ProfileError, match=r"control_rate_hz must be in \(0, 1000\]"):
        parse_profile(with_rate("1e300"), "p.toml")


def _rewrite_manifest(bundle, **changes) -> None:
    m = json.loads((bundle / "manifest.json").read_text()) | changes
    (bundle / "manifest.json").write_text(json.dumps(m))


def test_a_manifest_nan_is_refused_at_load(toy_bundle, tmp_path):
    from edgebc.runtime import load

    b = shutil.copytree(toy_bundle, tmp_path / "b")
    _rewrite_manifest(b, parity={"agreement": float("nan")})  # json.dumps writes the bare word NaN
    with pytest.raises(BundleError, match=r"parity.agreement: NaN is not a finite number"):
        load(b)


def test_a_manifest_name_cannot_steer_edge_runs_default_output(toy_bundle, tmp_path, monkeypatch, capsys):
    from edgebc.simharness.judge.evaluate import main

    b = shutil.copytree(toy_bundle, tmp_path / "b")
    _rewrite_manifest(b, name="../../../escaped")
    work = tmp_path / "a" / "b" / "c"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    assert main([str(b), "--routes", "1"]) == 2
    err = capsys.readouterr().err
    assert "name" in err and len(err.strip().splitlines()) == 1
    assert not list(tmp_path.rglob("escaped*")) and not (work / "runs").exists()


SUITE = FileKind("route suite", "edgebc.suite")


def test_a_file_output_is_never_an_input_nor_inside_one_even_with_force(toy_bundle, tmp_path):
    b = shutil.copytree(toy_bundle, tmp_path / "b")
    for out, why in [(b / "manifest.json", "lies inside the input"), (b, "is the input")]:
        for force in (False, True):
            with pytest.raises(OutputError, match=why):
                check_output_file(out, SUITE, inputs=[b], force=force, flag="--save-suite")


def test_a_file_output_replaces_only_its_own_kind_unless_forced(tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    with pytest.raises(OutputError, match="is not an edgebc route suite.*--force"):
        check_output_file(notes, SUITE, flag="--save-suite")
    assert check_output_file(notes, SUITE, force=True) == notes
    earlier = tmp_path / "s.json"
    earlier.write_text(json.dumps({"format": "edgebc.suite"}))
    assert check_output_file(earlier, SUITE) == earlier
    (tmp_path / "link.json").symlink_to(earlier)
    with pytest.raises(OutputError, match="symbolic link"):
        check_output_file(tmp_path / "link.json", SUITE)
    with pytest.raises(OutputError, match="not a regular file"):
        check_output_file(tmp_path, SUITE, force=True)


def test_edge_run_save_suite_never_destroys_the_bundle_or_a_users_file(toy_bundle, tmp_path, capsys):
    from edgebc.simharness.judge.evaluate import main

    b = shutil.copytree(toy_bundle, tmp_path / "b")
    manifest = (b / "manifest.json").read_bytes()
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    for target, why in [(b / "manifest.json", "lies inside the input"), (notes, "not an edgebc route suite")]:
        assert main([str(b), "--routes", "1", "--save-suite", str(target), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("edge-run: error: --save-suite") and why in err and "\n" not in err
    assert (b / "manifest.json").read_bytes() == manifest and notes.read_text() == "mine"
    assert not (tmp_path / "o").exists()


def test_edge_train_eval_out_never_overwrites_the_datasets_labels(tmp_path, capsys):
    pytest.importorskip("torch")
    from edgebc.bc.cli import main
    from edgebc.testing.synthpaths import write_dataset

    data = write_dataset(tmp_path / "d", n=8, episodes=2)
    labels = (data / "labels.csv").read_bytes()
    assert main(["eval", str(tmp_path / "run"), str(data), "--out", str(data / "labels.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--out" in err and "lies inside the input" in err and "\n" not in err
    assert (data / "labels.csv").read_bytes() == labels


def test_replacing_an_earlier_output_keeps_what_the_user_added(tmp_path):
    from edgebc.runtime.atomic import staged_dir

    out = tmp_path / "ds"
    with staged_dir(out) as d:
        (d / "meta.json").write_text("1")
        (d / "old-plot.png").write_text("stale")
    (out / "NOTES.txt").write_text("mine")
    with staged_dir(out) as d:
        (d / "meta.json").write_text("2")
    assert (out / "NOTES.txt").read_text() == "mine"  # the user's file survives the replacement
    assert (out / "meta.json").read_text() == "2"
    assert not (out / "old-plot.png").exists()  # what edgebc wrote before is replaced, not mixed in
    assert not list(tmp_path.glob(".ds.*"))


# ---- property-based: no reader of a typed schema raises anything but its one-line error ------------------------

_leaf = (st.none() | st.booleans() | st.integers() | st.integers(min_value=-(10**30), max_value=10**30)
         | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12))
_json = st.recursive(_leaf, lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids,
                                                                                        max_size=4), max_leaves=20)


def _near(valid: dict):
    """Objects shaped like ``valid`` with one key set to anything, or removed, or a random object."""
    keys = sorted(valid)
    mutate = st.tuples(st.sampled_from(keys), _json).map(lambda kv: valid | {kv[0]: kv[1]})
    drop = st.sampled_from(keys).map(lambda k: {x: v for x, v in valid.items() if x != k})
    return mutate | drop | st.dictionaries(st.text(max_size=8), _json, max_size=5)


def _one_line_or_ok(call, error: type[EdgeBCError]) -> None:
    try:
        call()
    except error as e:
        assert "\n" not in str(e), str(e)


SETTINGS = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(data=st.data())
def test_any_manifest_is_loaded_or_refused_in_one_line(toy_bundle, data):
    from edgebc.runtime.manifest import validate_manifest

    valid = json.loads((toy_bundle / "manifest.json").read_text())
    obj = data.draw(_near(valid))
    _one_line_or_ok(lambda: validate_manifest(obj), BundleError)


@SETTINGS
@given(data=st.data())
def test_any_suite_is_loaded_or_refused_in_one_line(data):
    from edgebc.simharness.judge.suite import Suite, SuiteError

    episode = data.draw(_near({"id": "a", "town_seed": 1000, "route_index": 0, "seed": 0, "start": [1.0, 2.0],
                               "goal": [3.0, 4.0]}))
    obj = data.draw(_near({"format": "edgebc.suite", "format_version": 1, "episodes": [episode]}))
    _one_line_or_ok(lambda: Suite.from_dict(obj), SuiteError)


@SETTINGS
@given(data=st.data())
def test_any_sweep_is_loaded_or_refused_in_one_line(data, tmp_path_factory):
    from edgebc.simharness.judge.sweepspec import SweepError, sweep_from_dict

    suite = data.draw(_near({"town_seeds": "1000-1003", "routes_per_town": 2}))
    axes = data.draw(_near({"latency_ms": [0, 100], "control_hz": [10]}))
    obj = data.draw(_near({"policies": ["expert"], "seeds": 2, "suite": suite, "axes": axes}))
    _one_line_or_ok(lambda: sweep_from_dict(obj), SweepError)


@SETTINGS
@given(data=st.data())
def test_any_layout_is_loaded_or_refused_in_one_line(data):
    from edgebc.simharness.errors import SimError
    from edgebc.simharness.world.layout import TownLayout
    from edgebc.simharness.world.town import generate_town

    valid = _small_town()
    obj = data.draw(_near(valid))
    key = data.draw(st.sampled_from(["traffic_lights", "obstacles", "buildings", "crosswalks", "nodes"]))
    if valid.get(key) and isinstance(obj.get(key), list) and obj[key]:
        obj[key] = [data.draw(_near(valid[key][0]))] + obj[key][1:]
    _one_line_or_ok(lambda: TownLayout.from_dict(obj), SimError)
    assert generate_town  # the valid town came from the generator


_TOWN: dict = {}


def _small_town() -> dict:
    from edgebc.simharness.world.town import generate_town

    if not _TOWN:
        _TOWN.update(generate_town(seed=3).to_dict())
    return json.loads(json.dumps(_TOWN))


@SETTINGS
@given(data=st.data())
def test_any_noise_or_dynamics_file_is_loaded_or_refused_in_one_line(data, tmp_path_factory):
    from edgebc.simharness.errors import SimError
    from edgebc.simharness.perturb import load_dynamics, load_noise

    kind = data.draw(st.sampled_from(["edgebc.noise", "edgebc.dynamics"]))
    valid = {"format": kind, "format_version": 1, "base": "consumer" if kind == "edgebc.noise" else "nominal",
             **({"sigma_m": 1.0, "fix_hz": 5.0} if kind == "edgebc.noise" else {"mass_range": [60, 90]})}
    obj = data.draw(_near(valid))
    p = tmp_path_factory.mktemp("p") / "p.json"
    p.write_text(json.dumps(obj))
    _one_line_or_ok(lambda: (load_noise if kind == "edgebc.noise" else load_dynamics)(str(p)), SimError)


@SETTINGS
@given(raw=st.binary(max_size=200) | _json.map(lambda o: json.dumps(o).encode()))
def test_any_bytes_are_parsed_or_refused_in_one_line(raw):
    _one_line_or_ok(lambda: versioned.parse_object(raw, "f.json", error=BundleError, fix="fix"), BundleError)
    _one_line_or_ok(lambda: versioned.parse_toml(raw, "f.toml", error=BundleError, fix="fix"), BundleError)


def test_edge_train_config_nesting_deep_is_one_line(tmp_path, capsys):
    pytest.importorskip("torch")
    from edgebc.bc.cli import main

    (tmp_path / "config.json").write_text("{\"a\": " + "[" * 50_000 + "]" * 50_000 + "}")
    assert main([str(tmp_path / "data"), "--config", str(tmp_path / "config.json"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert "nests deeper than 64 levels" in err and "\n" not in err and "Traceback" not in err


def test_a_layout_entry_with_a_newline_in_a_key_is_refused_in_one_line():
    """Found by the property test above: the TypeError naming the unknown key carried its newline into the
    message."""
    from edgebc.simharness.errors import SimError
    from edgebc.simharness.world.layout import TownLayout

    for key in ("obstacles", "traffic_lights", "crosswalks"):
        obj = _small_town()
        obj[key] = [{"\n": None}]
        _one_line_or_ok(lambda: TownLayout.from_dict(obj), SimError)  # noqa: B023 (called at once)
