"""edge-profile on the toy bundle: honest statistics, memory from a fresh process, verdicts, and one-line CLI errors."""
from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from edgebc.runtime.errors import BundleError, ProfileError
from edgebc.runtime.profiler import PERCENTILES, main, measure, profile_bundle

# Small runs: the point is correctness, not a benchmark.
FAST = ["--frames", "150", "--min-seconds", "0", "--warmup", "5"]

TINY = """
name = "tiny"
description = "a device no bundle fits"
[hardware]
cpu = "1x tiny core"
arch = "x86_64"
cores = 1
clock_ghz = 0.1
ram_gb = 0.5
source = "a test"
[runtime]
threads = 1
[budget]
control_rate_hz = 1000
latency_share = 0.00001
memory_mb = 1
model_size_mb = 0.001
rationale = "every budget is far too small"
"""


@pytest.fixture(scope="module")
def cpu_run(toy_bundle, tmp_path_factory):
    out = tmp_path_factory.mktemp("prof") / "out"
    rc = main([str(toy_bundle), "--profile", "cpu-2core", "--out", str(out), "--strict", *FAST])
    return rc, out, json.loads((out / "profile.json").read_text()), toy_bundle


def test_writes_json_markdown_and_histogram(cpu_run):
    rc, out, report, bundle = cpu_run
    assert rc == 0 and report["pass"] is True  # the toy bundle fits a 2-core host easily
    assert (out / "latency_hist.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "profile.md").read_text()
    assert "PASS" in md and "latency_p99_ms" in md and "emulated" in md
    assert {v["budget"] for v in report["verdicts"]} == {"latency_p99_ms", "memory_peak_rss_mb", "model_size_mb"}
    assert report["bundle"]["size_loaded_bytes"] == (bundle / "model.onnx").stat().st_size


def test_statistics_match_a_recomputation_from_the_raw_samples(cpu_run):
    r = cpu_run[2]
    total = np.asarray(r["samples_ms"]["total"])
    lat = r["timing"]["latency_ms"]
    assert len(total) == lat["n"] == r["run"]["frames"] >= 150
    assert lat["mean"] == pytest.approx(total.mean(), rel=1e-9)
    assert lat["std"] == pytest.approx(total.std(ddof=1), rel=1e-9)
    assert lat["cov"] == pytest.approx(total.std(ddof=1) / total.mean(), rel=1e-9)
    assert (lat["min"], lat["max"]) == (total.min(), total.max())
    for p in PERCENTILES:
        key = "p" + f"{p:g}".replace(".", "_")
        assert lat[key] == pytest.approx(np.percentile(total, p), rel=1e-9)
    assert lat["fps"] == pytest.approx(1000 / total.mean(), rel=1e-9)
    # The stages add up to the frame time, and each stage's statistics come from its own samples.
    stages = sum(np.asarray(r["samples_ms"][k]) for k in ("preprocess", "inference", "postprocess"))
    np.testing.assert_allclose(stages, total, atol=3e-4)
    inf = np.asarray(r["samples_ms"]["inference"])
    assert r["timing"]["stages_ms"]["inference"]["p50"] == pytest.approx(np.percentile(inf, 50), rel=1e-9)
    assert 0 < r["timing"]["load_ms"] and 0 < r["timing"]["first_inference_ms"]


def test_memory_is_measured_in_a_fresh_subprocess(cpu_run):
    r = cpu_run[2]
    m = r["memory"]
    assert m["pid"] != os.getpid() and m["profiler_pid"] == os.getpid()
    assert "VmHWM" in m["source"]
    raw = m["raw_kb"]
    assert raw["end"]["VmHWM"] >= raw["after_load"]["VmRSS"] >= raw["start"]["VmRSS"] > 0
    assert m["peak_rss_mb"] == pytest.approx(raw["end"]["VmHWM"] / 1024)
    assert m["heavy_modules_loaded"] == []  # no torch, bc, simharness or matplotlib in the policy process
    # A fresh process with only the runtime loaded: far smaller than a pytest process with everything imported.
    assert 10 < m["peak_rss_mb"] < 400


def test_tiny_budget_fails_and_strict_exits_nonzero(toy_bundle, tmp_path, capsys):
    prof = tmp_path / "tiny.toml"
    prof.write_text(TINY)
    out = tmp_path / "out"
    assert main([str(toy_bundle), "--profile", str(prof), "--out", str(out), "--strict", *FAST]) == 1
    r = json.loads((out / "profile.json").read_text())
    assert r["pass"] is False and all(not v["pass"] and v["margin"] < 0 for v in r["verdicts"])
    assert r["emulation"]["threads_used"] == 1
    if len(os.sched_getaffinity(0)) > 1:  # a 1-core device on a bigger host: the policy process is pinned to one core
        assert len(r["emulation"]["cpus_pinned"]) == 1
        assert r["emulation"]["cpus_seen_by_policy"] == r["emulation"]["cpus_pinned"]
    assert "FAIL" in capsys.readouterr().out
    # Without --strict the same verdict is reported but the exit code stays 0.
    assert main([str(toy_bundle), "--profile", str(prof), "--out", str(out), *FAST]) == 0


def test_estimate_is_labelled_and_used_for_other_devices(toy_bundle, tmp_path):
    r = profile_bundle(toy_bundle, "jetson-nano", frames=100, min_seconds=0, warmup=2)
    est, lat = r["estimate"], r["timing"]["latency_ms"]
    assert est["p99_ms"] == pytest.approx(lat["p99"] / est["relative_speed"])
    v = next(v for v in r["verdicts"] if v["budget"] == "latency_p99_ms")
    assert v["value"] == pytest.approx(est["p99_ms"]) and "estimated" in v["basis"]
    assert "ESTIMATE" in est["note"] and "an estimate" in r["emulation"]["summary"]
    assert any("aarch64" in x for x in r["emulation"]["not_emulated"])


def test_dataset_frames_are_the_inputs(toy_bundle, tmp_path):
    from edgebc.testing.synthpaths import write_dataset

    ds = write_dataset(tmp_path / "ds", n=12, episodes=2)
    r = profile_bundle(toy_bundle, "cpu-2core", images=ds, frames=50, min_seconds=0, warmup=0)
    assert r["inputs"]["source"] == f"dataset {ds}" and r["inputs"]["unique_frames"] == 12
    with pytest.raises(ProfileError, match="all frames are zero"):
        measure(toy_bundle, np.zeros((4, 64, 64), np.uint8), frames=1, min_seconds=0, warmup=0)


def test_cli_errors_are_one_line_with_exit_2(toy_bundle, tmp_path, capsys):
    cases = [[str(tmp_path / "missing"), "--profile", "cpu-2core"],
             [str(toy_bundle), "--profile", "no-such-device"],
             [str(toy_bundle), "--images", str(tmp_path / "nods")]]
    bad = tmp_path / "corrupt"
    shutil.copytree(toy_bundle, bad)
    m = json.loads((bad / "manifest.json").read_text())
    (bad / "model.onnx").write_bytes(b"not an onnx model")
    from edgebc.runtime.manifest import sha256_file

    m["artifacts"][0] |= {"sha256": sha256_file(bad / "model.onnx"), "bytes": (bad / "model.onnx").stat().st_size}
    (bad / "manifest.json").write_text(json.dumps(m))
    cases.append([str(bad), *FAST])  # fails inside the measuring process: still one line
    expect = [
        "bundle not found",
        "unknown device profile 'no-such-device'",
        "dataset not found",
        "onnxruntime cannot load",
    ]
    for argv, msg in zip(cases, expect):
        assert main([*argv, "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("edge-profile: error:") and msg in err and "\n" not in err
    assert not (tmp_path / "o").exists()  # nothing half-written
    with pytest.raises(BundleError):
        profile_bundle(bad, "cpu-2core", frames=1, min_seconds=0, warmup=0)


def test_profiler_and_profiles_import_without_torch():
    import subprocess
    import sys

    code = (
        "import sys, edgebc.runtime.profiler, edgebc.runtime.device; "
        "bad = [m for m in ('torch', 'edgebc.bc', 'edgebc.simharness') if m in sys.modules]; "
        "print(*bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, f"imported: {r.stdout} {r.stderr}"


@pytest.mark.parametrize("argv, want", [
    (["--frames", "0"], "argument --frames: expected an integer in [100, 10000000], got 0"),
    (["--frames", "10"], "got 10"),
    (["--warmup", "-1"], "argument --warmup"),
    (["--min-seconds", "inf"], "argument --min-seconds"),
])
def test_out_of_range_arguments_are_one_line(toy_bundle, tmp_path, capsys, argv, want):
    assert main([str(toy_bundle), "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("edge-profile: error:") and want in err[0], err
    assert not (tmp_path / "o").exists()


def test_a_previous_profile_is_replaced(cpu_run, tmp_path):
    _, first, _, bundle = cpu_run
    out = shutil.copytree(first, tmp_path / "again")
    assert main([str(bundle), "--out", str(out), *FAST]) == 0
    assert json.loads((out / "profile.json").read_text())["format"] == "edgebc.profile"
