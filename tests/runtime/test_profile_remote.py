"""edge-profile --on PREFIX (the measurement runs behind a command prefix, here a runtime-only venv) and compare."""
from __future__ import annotations

import json

FAST = ["--frames", "100", "--min-seconds", "0", "--warmup", "2"]


def test_profile_through_a_prefix_runs_in_the_lean_venv_and_says_measured_on_device(
    lean_python, toy_hybrid_bundle, tmp_path, capsys
):
    from edgebc.runtime.profiler import main

    # A second machine, simulated: an emptied environment whose only python is the runtime-only venv's.
    prefix = f"env -i PATH={lean_python.parent}:/usr/bin:/bin bash -c"
    out = tmp_path / "dev"
    key = toy_hybrid_bundle.parent / "trusted.pub"  # travels with the bundle: the device cannot read this host
    assert main([str(toy_hybrid_bundle), "--on", prefix, "--remote-python", "python", "--profile", "jetson-nano",
                 "--trusted-keys", str(key), "--out", str(out), *FAST]) == 0
    r = json.loads((out / "profile.json").read_text())
    assert r["measured_on"] == "DEVICE" and r["estimate"] is None  # measured, so nothing is scaled
    assert r["emulation"]["measured_on_device"] and r["emulation"]["prefix"] == prefix
    assert "MEASURED ON DEVICE" in r["emulation"]["summary"] and str(lean_python.parent) in r["emulation"]["summary"]
    assert r["memory"]["heavy_modules_loaded"] == []  # no treelite/tl2cgen/cv2 there: the library ran via ctypes
    assert r["bundle"]["provenance"]["engine"] == "tl2cgen" and r["bundle"]["provenance"]["trusted"]
    lat = next(v for v in r["verdicts"] if v["budget"] == "latency_p99_ms")
    assert lat["basis"].startswith("MEASURED ON DEVICE") and r["timing"]["latency_ms"]["n"] >= 100
    assert "MEASURED ON DEVICE" in (out / "profile.md").read_text()
    assert "MEASURED ON DEVICE" in capsys.readouterr().out


def test_a_prefix_that_reaches_no_edgebc_is_one_line(toy_bundle, tmp_path, capsys):
    from edgebc.runtime.profiler import main

    assert main([str(toy_bundle), "--on", "env -i PATH=/usr/bin:/bin bash -c", "--remote-python", "no-such-python",
                 "--out", str(tmp_path / "o"), *FAST]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("edge-profile: error: --on") and "pip install edgebc" in err and "\n" not in err


def test_compare_puts_reports_side_by_side_and_draws_one_plot(toy_bundle, toy_int8_bundle, tmp_path, capsys):
    from edgebc.runtime.profiler import main

    for name, bundle, prof in (("a", toy_bundle, "cpu-2core"), ("b", toy_int8_bundle, "jetson-nano")):
        assert main([str(bundle), "--profile", prof, "--out", str(tmp_path / name), *FAST]) == 0
    capsys.readouterr()
    out = tmp_path / "cmp"
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b" / "profile.json"), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and not ln.startswith("| report |")]
    assert len(rows) == 2 and "toy (onnx, fp32)" in rows[0] and "toy-int8 (onnx, int8)" in rows[1]
    assert "this host" in rows[0] and "ESTIMATED" in rows[1]  # jetson-nano latency is scaled, and says so
    assert (out / "compare.png").read_bytes()[:4] == b"\x89PNG" and "| report |" in (out / "compare.md").read_text()
    assert json.loads((out / "compare.json").read_text())["rows"][1]["profile"] == "jetson-nano"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    assert main(["compare", str(tmp_path / "a"), "--out", str(mine)]) == 2  # not a comparison: refused, kept
    assert (mine / "notes.txt").read_text() == "keep me" and "--force" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{}")
    assert main(["compare", str(tmp_path / "bad.json"), "--out", str(tmp_path / "c2")]) == 2
    assert "not an edge-profile report" in capsys.readouterr().err
