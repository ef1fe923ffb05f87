"""Execution providers on a CPU-only host: parsing, filtering, fallback warnings, strict refusals, reporting, parity."""
from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest

from edgebc.runtime import load
from edgebc.runtime.errors import ProviderError
from edgebc.runtime.manifest import artifact_entry
from edgebc.runtime.providers import (
    CPU,
    PARITY_FRAMES,
    ExecutionConfig,
    ProviderFallbackWarning,
    parse_providers,
    plan,
    provider_options,
    resolve,
)

CUDA, TRT = "CUDAExecutionProvider", "TensorrtExecutionProvider"


def test_parse_short_and_full_names_in_order():
    assert parse_providers("tensorrt, cuda,cpu") == (TRT, CUDA, CPU)
    assert parse_providers(["CUDAExecutionProvider", "cpu", "cuda"]) == (CUDA, CPU)
    assert parse_providers("AUTO") == ("auto",)
    for bad, msg in (("gpu", "unknown execution provider 'gpu'"), ("", "no execution provider"),
                     ("auto,cpu", "cannot be combined")):
        with pytest.raises(ProviderError, match=msg):
            parse_providers(bad)


def test_resolve_filters_by_what_onnxruntime_offers_and_keeps_cpu_last():
    assert resolve((TRT, CUDA, CPU), [CUDA, CPU]) == ([CUDA, CPU], [TRT])
    assert resolve((CUDA,), [CPU]) == ([CPU], [CUDA])
    assert resolve(("auto",), [CPU, CUDA, TRT]) == ([TRT, CUDA, CPU], [])  # best first, whatever order ORT lists


def test_tensorrt_and_cuda_options_are_the_documented_ones():
    cfg = ExecutionConfig(providers=(TRT, CUDA), device_id=1, trt_fp16=True, trt_cache_dir="/tmp/trt")
    trt = provider_options(TRT, cfg, int8=True)
    assert trt == {"device_id": 1, "trt_fp16_enable": True, "trt_int8_enable": True,
                   "trt_engine_cache_enable": True, "trt_engine_cache_path": "/tmp/trt",
                   "trt_timing_cache_enable": True, "trt_timing_cache_path": "/tmp/trt"}
    assert provider_options(TRT, cfg, int8=False)["trt_int8_enable"] is False  # fp32 bundle: no int8 engine
    assert provider_options(CUDA, cfg, int8=False) == {"device_id": 1}
    assert provider_options(CPU, cfg, int8=False) == {}
    p = plan(cfg, int8=False, available=[TRT, CUDA, CPU])
    assert p["providers"] == [TRT, CUDA, CPU] and p["provider_options"][1] == {"device_id": 1}


def test_cpu_default_is_silent_and_reported(toy_bundle):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        policy = load(toy_bundle)
        assert policy.providers == [CPU]
        assert load(toy_bundle, providers="cpu").providers == [CPU]


def test_missing_gpu_provider_falls_back_with_a_warning_or_refuses_when_strict(toy_bundle, monkeypatch):
    import onnxruntime

    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: [CPU])
    with pytest.warns(ProviderFallbackWarning, match="CUDAExecutionProvider not available"):
        policy = load(toy_bundle, providers="cuda,cpu")
    assert policy.providers == [CPU]
    assert policy.execution["missing"] == [CUDA] and policy.execution["requested"] == [CUDA, CPU]
    assert "parity" not in policy.execution  # nothing but the CPU runs: nothing to check
    with pytest.raises(ProviderError, match="refused: strict"):
        load(toy_bundle, providers="tensorrt,cuda", strict=True)


def test_provider_listed_but_not_enabled_is_a_fallback(toy_bundle, monkeypatch):
    # A CUDA build without a working driver lists CUDA as available, then runs on CPU: that must not be silent.
    import onnxruntime

    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: [CUDA, CPU])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # onnxruntime's own warning about the missing provider
        with pytest.warns(ProviderFallbackWarning, match="did not enable CUDAExecutionProvider"):
            load(toy_bundle, providers="cuda")
        with pytest.raises(ProviderError, match="did not enable"):
            load(toy_bundle, providers="cuda", strict=True)


def _with_parity_frames(src, dst, corrupt: bool = False):
    shutil.copytree(src, dst)
    images = np.zeros((16, 64, 64), np.uint8)
    for k, img in enumerate(images):
        img[:, 4 + 3 * k] = 255  # a vertical path line sweeping left to right: all three directions occur
    probs = load(dst).predict_proba(images)
    if corrupt:
        probs = np.roll(probs, 1, axis=1)  # every recorded decision now differs from what the graph does
    np.savez_compressed(dst / PARITY_FRAMES, images=images, probs=probs)
    m = json.loads((dst / "manifest.json").read_text())
    m["artifacts"].append(artifact_entry(dst, PARITY_FRAMES, "reference", "npz"))
    m["parity"] = {"min_agreement": 0.99}
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


@pytest.fixture()
def fake_gpu(monkeypatch):
    """onnxruntime claims CUDA ran the graph (it really ran on CPU), so the accelerator path is exercised."""
    import onnxruntime

    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: [CUDA, CPU])
    monkeypatch.setattr(onnxruntime.InferenceSession, "get_providers", lambda self: [CUDA, CPU])


def test_accelerator_is_checked_against_recorded_parity_frames(toy_bundle, tmp_path, fake_gpu):
    good = _with_parity_frames(toy_bundle, tmp_path / "good")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        policy = load(good, providers="cuda,cpu")
    assert policy.providers == [CUDA, CPU]
    par = policy.execution["parity"]
    assert par["checked"] and par["passed"] and par["frames"] == 16 and par["agreement"] == 1.0
    bad = _with_parity_frames(toy_bundle, tmp_path / "bad", corrupt=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        with pytest.raises(ProviderError, match="agrees with its recorded outputs on only 0.0000 of 16"):
            load(bad, providers="cuda,cpu")


def test_accelerator_without_recorded_frames_is_warned_unchecked(toy_bundle, fake_gpu):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        warnings.simplefilter("error", ProviderFallbackWarning)
        with pytest.raises(ProviderFallbackWarning, match="no recorded parity frames"):
            load(toy_bundle, providers="cuda")


def test_profile_report_records_providers(toy_bundle, tmp_path, monkeypatch):
    from edgebc.runtime.profiler import profile_bundle

    r = profile_bundle(toy_bundle, "cpu-2core", frames=100, min_seconds=0, warmup=1, providers="cpu")
    assert r["execution"]["used"] == [CPU] and r["execution"]["requested"] == [CPU]


def test_edge_profile_reports_a_fallback_and_strict_refuses_it(toy_bundle, tmp_path, capsys):
    from edgebc.runtime.profiler import main

    fast = ["--frames", "100", "--min-seconds", "0", "--warmup", "1"]
    out = tmp_path / "p"
    # This host's onnxruntime has no CUDA (the test suite runs on CPU): the policy process falls back to CPU.
    assert main([str(toy_bundle), "--providers", "cuda,cpu", "--out", str(out), *fast]) == 0
    r = json.loads((out / "profile.json").read_text())
    assert r["execution"]["used"] == [CPU] and r["execution"]["missing"] == [CUDA]
    assert any("CUDAExecutionProvider not available" in w for w in r["warnings"])
    assert "execution providers | CPU" in (out / "profile.md").read_text()
    capsys.readouterr()
    assert main([str(toy_bundle), "--providers", "cuda", "--strict", "--out", str(tmp_path / "q"), *fast]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("edge-profile: error:") and "refused: strict" in err and "\n" not in err


@pytest.mark.parametrize("module", ["edgebc.simharness.judge.evaluate", "edgebc.serve.app"])
def test_edge_run_and_edge_serve_take_the_same_provider_flags(module):
    import importlib

    from edgebc.runtime.providers import config_from_args

    parser = importlib.import_module(module).build_parser()
    assert config_from_args(parser.parse_args(["b"])) is None  # the default stays plain CPU
    cfg = config_from_args(
        parser.parse_args(["b", "--providers", "tensorrt,cuda", "--device-id", "1", "--trt-fp16", "--strict"])
    )
    assert cfg.providers == (TRT, CUDA) and cfg.device_id == 1 and cfg.trt_fp16 and cfg.strict


def test_edge_serve_model_endpoint_names_the_providers(toy_bundle):
    from fastapi.testclient import TestClient

    from edgebc.serve.app import create_app

    app = create_app(toy_bundle, execution=ExecutionConfig().to_dict())
    with TestClient(app, base_url="http://localhost") as client:
        assert client.get("/model").json()["execution"]["providers"] == [CPU]
