"""Device profiles: the packaged ones load with derived budgets; bad TOML files are refused with clear messages."""
from __future__ import annotations

import pytest

from edgebc.runtime.device import load_profile, parse_profile, profile_names
from edgebc.runtime.errors import ProfileError

GOOD = """
name = "board"
description = "a test board"
[hardware]
cpu = "2x test core"
arch = "aarch64"
cores = 2
clock_ghz = 1.0
ram_gb = 1
source = "made up for a test"
[runtime]
threads = 2
[budget]
control_rate_hz = 10
latency_share = 0.5
memory_mb = 64
model_size_mb = 0.5
rationale = "test"
"""


def test_packaged_profiles_load_with_derived_latency_budget():
    names = profile_names()
    for required in ("cpu-2core", "jetson-nano", "jetson-orin-nano", "raspberry-pi-5"):
        assert required in names
    for n in names:
        p = load_profile(n)
        assert p.name == n and 1 <= p.threads <= p.hardware.cores
        assert p.budget.latency_p99_ms == pytest.approx(p.budget.latency_share * 1000 / p.budget.control_rate_hz)
        assert f"{p.budget.control_rate_hz:g} Hz" in p.budget.derivation()
        if p.speed_estimate is not None:  # an estimate must say where it comes from
            assert p.speed_estimate.source and p.speed_estimate.reference
    nano = load_profile("jetson-nano")
    assert (nano.hardware.cores, nano.hardware.clock_ghz, nano.hardware.ram_gb) == (4, 1.43, 4.0)
    assert load_profile("cpu-2core").speed_estimate is None  # this host: nothing to estimate


def test_power_mode_caps_threads_and_scales_the_estimate():
    nano = load_profile("jetson-nano")
    five = load_profile("jetson-nano:5W")
    assert five.threads == 2 and five.name == "jetson-nano:5W"
    assert five.speed_estimate.relative_speed == pytest.approx(nano.speed_estimate.relative_speed * 0.918 / 1.43)
    with pytest.raises(ProfileError, match="unknown power mode 'turbo'.*MAXN"):
        load_profile("jetson-nano:turbo")


def test_profile_by_path(tmp_path):
    f = tmp_path / "board.toml"
    f.write_text(GOOD)
    p = load_profile(f)
    assert p.name == "board" and p.budget.latency_p99_ms == pytest.approx(50.0)
    assert p.hardware.ram_gb == 1.0 and isinstance(p.hardware.ram_gb, float)


@pytest.mark.parametrize("edit, message", [
    (lambda s: s + 'colour = "red"\n', "unknown key.*colour"),
    (lambda s: s.replace('rationale = "test"', 'rationale = "test"\nmemroy_mb = 3'), "unknown key.*budget.memroy_mb"),
    (lambda s: s.replace("[runtime]\nthreads = 2", "[runtime]\nthreads = 2\nspin = true"), "unknown key.*runtime.spin"),
    (lambda s: s.replace("memory_mb = 64\n", ""), "missing field budget.memory_mb"),
    (lambda s: s.replace("[runtime]\nthreads = 2\n", ""), "missing field runtime.threads"),
    (lambda s: s.replace("cores = 2", 'cores = "two"'), "hardware.cores must be int.*'two'"),
    (lambda s: s.replace("clock_ghz = 1.0", "clock_ghz = true"), "hardware.clock_ghz must be float"),
    (lambda s: s.replace("threads = 2", "threads = 1.5"), "runtime.threads must be int"),
    (lambda s: s.replace("threads = 2", "threads = 8"), "threads \\(8\\) exceeds hardware.cores"),
    (lambda s: s.replace("latency_share = 0.5", "latency_share = 1.5"), "latency_share must be in"),
    (lambda s: s.replace("[hardware]", "[hardware\n"), "not valid TOML"),
])
def test_bad_profiles_are_refused_with_the_key_named(tmp_path, edit, message):
    f = tmp_path / "bad.toml"
    f.write_text(edit(GOOD))
    with pytest.raises(ProfileError, match=message) as e:
        load_profile(f)
    assert str(f) in str(e.value)


def test_unknown_profile_name_lists_the_packaged_ones():
    with pytest.raises(ProfileError, match="unknown device profile 'jetson-nanoo'.*jetson-nano"):
        load_profile("jetson-nanoo")
    with pytest.raises(ProfileError, match="not found"):
        load_profile("no/such/file.toml")
    with pytest.raises(ProfileError, match="x.toml: power_modes must be a list"):
        parse_profile('power_modes = "MAXN"\n' + GOOD, "x.toml")
