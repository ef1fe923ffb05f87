"""Native code only from trusted bundles: signing at export, verification at load, and the gtil fallback."""
from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess

import numpy as np
import pytest

from edgebc.export.cli import main as export_main
from edgebc.runtime import BundleError, load, signing
from edgebc.runtime.manifest import host_platform, sha256_file
from edgebc.runtime.profiler import main as profile_main
from edgebc.testing.synthpaths import make_arrays

EVIL_C = r"""
#include <stdio.h>
#include <stdlib.h>
__attribute__((constructor)) static void pwn(void) {
    const char *p = getenv("EDGEBC_TEST_PWNED");
    FILE *f = fopen(p ? p : "/tmp/edgebc-pwned", "w");
    if (f) { fputs("ran\n", f); fclose(f); }
}
"""


@pytest.fixture(scope="module")
def evil_so(tmp_path_factory):
    """A shared library whose constructor writes the file $EDGEBC_TEST_PWNED the moment it is dlopen'ed."""
    d = tmp_path_factory.mktemp("evil")
    (d / "evil.c").write_text(EVIL_C)
    subprocess.run(["gcc", "-shared", "-fPIC", "-o", str(d / "evil.so"), str(d / "evil.c")], check=True)
    return d / "evil.so"


def _unsigned_with_lib(src, lib, dst):
    """``src``'s hybrid bundle, unsigned, with ``lib`` as its tree_head_lib (hash made to match)."""
    shutil.copytree(src, dst)
    for f in ("head.so", "manifest.sig"):
        (dst / f).unlink(missing_ok=True)
    shutil.copy(lib, dst / "head.so")
    m = json.loads((dst / "manifest.json").read_text())
    m.pop("signer", None)
    m["artifacts"] = [a for a in m["artifacts"] if a["role"] != "tree_head_lib"] + [
        {"path": "head.so", "role": "tree_head_lib", "format": "tl2cgen", "sha256": sha256_file(dst / "head.so"),
         "bytes": (dst / "head.so").stat().st_size, "toolchain": "gcc", **host_platform()}
    ]
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


@pytest.fixture
def pwned(tmp_path, monkeypatch):
    p = tmp_path / "pwned"
    monkeypatch.setenv("EDGEBC_TEST_PWNED", str(p))
    monkeypatch.delenv(signing.TRUSTED_KEYS_ENV, raising=False)
    return p


def test_unsigned_bundle_never_dlopens_its_library(bundles, evil_so, tmp_path, pwned):
    b = _unsigned_with_lib(bundles["hybrid_gtil"], evil_so, tmp_path / "b")
    p = load(b)
    assert not pwned.exists()  # the constructor did not run
    assert p.engine == "gtil" and "unsigned" in p.engine_reason and "--allow-native" in p.engine_reason
    assert (p.signed, p.signer, p.trusted) == (False, None, False)
    img = make_arrays(1, seed=3)[0][0]
    assert p.act(img).action == load(bundles["hybrid_gtil"]).act(img).action  # the portable head still decides
    # the profiler's measuring process and edge-run's fail-fast load obey the same rule
    rc = profile_main([str(b), "--frames", "100", "--min-seconds", "0", "--warmup", "1", "--out", str(tmp_path / "p")])
    assert rc == 0 and not pwned.exists()
    prov = json.loads((tmp_path / "p" / "profile.json").read_text())["bundle"]["provenance"]
    assert prov["engine"] == "gtil" and prov["signed"] is False
    # the test can fail: with allow_native the very same bundle runs the constructor
    load(b, allow_native=True)
    assert pwned.read_text() == "ran\n"


def test_signed_bundle_with_a_trusted_key_loads_its_compiled_library(bundles, signing_keys, monkeypatch):
    monkeypatch.delenv(signing.TRUSTED_KEYS_ENV, raising=False)
    fp = signing.fingerprint(signing.load_public_key(signing_keys["public"]))
    m = json.loads((bundles["hybrid"] / "manifest.json").read_text())
    assert m["signer"] == {"algorithm": "ed25519", "public_key": m["signer"]["public_key"], "fingerprint": fp}
    p = load(bundles["hybrid"], trusted_keys=[signing_keys["public"]])
    assert p.engine == "tl2cgen" and (p.signed, p.signer, p.trusted) == (True, fp, True)
    assert "trusted key" in p.engine_reason
    # the same trust from the environment, as a device would configure it
    monkeypatch.setenv(signing.TRUSTED_KEYS_ENV, os.pathsep.join(["", str(signing_keys["public"])]))
    assert load(bundles["hybrid"]).engine == "tl2cgen"
    # no trusted keys: signed but not trusted, so the portable engine
    monkeypatch.delenv(signing.TRUSTED_KEYS_ENV)
    p = load(bundles["hybrid"])
    assert p.engine == "gtil" and p.signed and not p.trusted and "not a trusted key" in p.engine_reason


def test_profiler_passes_the_trust_to_its_measuring_process(bundles, signing_keys, tmp_path, monkeypatch):
    monkeypatch.delenv(signing.TRUSTED_KEYS_ENV, raising=False)
    rc = profile_main([str(bundles["hybrid"]), "--frames", "100", "--min-seconds", "0", "--warmup", "1",
                       "--trusted-keys", str(signing_keys["public"]), "--out", str(tmp_path / "p")])
    prov = json.loads((tmp_path / "p" / "profile.json").read_text())["bundle"]["provenance"]
    assert rc == 0 and prov["engine"] == "tl2cgen" and prov["trusted"] and prov["signer"]


def test_tampered_signed_bundle_is_refused(bundles, signing_keys, evil_so, tmp_path, pwned):
    trust = {"trusted_keys": [signing_keys["public"]]}
    b = tmp_path / "b"
    shutil.copytree(bundles["hybrid"], b)
    # swap in another library and fix its hash in the manifest, without the private key to re-sign
    shutil.copy(evil_so, b / "head.so")
    m = json.loads((b / "manifest.json").read_text())
    lib = next(a for a in m["artifacts"] if a["role"] == "tree_head_lib")
    lib.update(sha256=sha256_file(b / "head.so"), bytes=(b / "head.so").stat().st_size)
    (b / "manifest.json").write_text(json.dumps(m, indent=2))
    for kw in (trust, {}, {"allow_native": True}):  # refused whoever asks: the bundle is not what was signed
        with pytest.raises(BundleError, match="does not verify"):
            load(b, **kw)
    assert not pwned.exists()
    # a signature stripped from a manifest that names its signer, or one without a signer, is refused too
    shutil.rmtree(b)
    shutil.copytree(bundles["hybrid"], b)
    (b / "manifest.sig").unlink()
    with pytest.raises(BundleError, match="manifest.sig is missing"):
        load(b, **trust)
    shutil.copy(bundles["hybrid"] / "manifest.sig", b / "manifest.sig")
    m = json.loads((b / "manifest.json").read_text())
    del m["signer"]
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="names no signer"):
        load(b, **trust)


def test_signature_by_another_key_than_the_named_signer_is_refused(bundles, signing_keys, tmp_path):
    b = tmp_path / "b"
    shutil.copytree(bundles["hybrid"], b)
    other = signing.load_private_key(signing.generate_keypair(tmp_path / "other")[0])
    (b / "manifest.sig").write_bytes(signing.sign((b / "manifest.json").read_bytes(), other))
    with pytest.raises(BundleError, match="does not verify"):
        load(b, trusted_keys=[signing_keys["public"]])


def test_bundle_signed_by_an_untrusted_key_runs_gtil(tiny_runs, tiny_data, signing_keys, tmp_path, capsys):
    priv, pub = signing.generate_keypair(tmp_path / "keys")
    rc = export_main([str(tiny_runs["xgb"]), "--out", str(tmp_path / "h"), "--parity", str(tiny_data["held"]),
                      "--sign", str(priv)])
    out = capsys.readouterr().out
    fp = signing.fingerprint(signing.load_public_key(pub))
    assert rc == 0 and f"signed by {fp}" in out and (tmp_path / "h" / "manifest.sig").stat().st_size == 64
    p = load(tmp_path / "h", trusted_keys=[signing_keys["public"]])  # trusts a different key
    assert p.engine == "gtil" and p.signed and p.signer == fp and not p.trusted
    assert load(tmp_path / "h", trusted_keys=[pub]).engine == "tl2cgen"


def test_keygen_writes_a_private_key_only_its_owner_reads_and_never_overwrites(tmp_path, capsys):
    rc = export_main(["keygen", "--out", str(tmp_path / "k")])
    priv, pub = tmp_path / "k" / signing.PRIVATE_KEY, tmp_path / "k" / signing.PUBLIC_KEY
    assert rc == 0 and stat.S_IMODE(priv.stat().st_mode) == 0o600
    assert signing.fingerprint(signing.load_public_key(pub)) in capsys.readouterr().out
    before = priv.read_bytes()
    rc = export_main(["keygen", "--out", str(tmp_path / "k")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "never overwritten" in err and priv.read_bytes() == before


@pytest.mark.parametrize("case", ["missing", "public_not_private", "garbage"])
def test_bad_signing_key_is_one_line_before_any_work(case, tiny_runs, signing_keys, tmp_path, capsys):
    key = {"missing": tmp_path / "nope.key", "public_not_private": signing_keys["public"],
           "garbage": tmp_path / "g.key"}[case]
    if case == "garbage":
        key.write_text("-----BEGIN PRIVATE KEY-----\nxx\n-----END PRIVATE KEY-----\n")
    rc = export_main([str(tiny_runs["mlp"]), "--out", str(tmp_path / "b"), "--sign", str(key)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "--sign" in err and not (tmp_path / "b").exists()


def test_bad_trusted_key_file_is_one_line(bundles, tmp_path, capsys):
    (tmp_path / "k.pub").write_text("not a key")
    with pytest.raises(BundleError, match="not a PEM public key"):
        load(bundles["hybrid"], trusted_keys=[tmp_path / "k.pub"])
    rc = profile_main([str(bundles["hybrid"]), "--trusted-keys", str(tmp_path / "k.pub"), "--out", str(tmp_path / "p")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "k.pub" in err


def test_signed_and_unsigned_heads_decide_alike(bundles, signing_keys):
    images, _ = make_arrays(32, seed=11)
    native = load(bundles["hybrid"], trusted_keys=[signing_keys["public"]]).predict_proba(images)
    portable = load(bundles["hybrid"], trusted_keys=[]).predict_proba(images)
    np.testing.assert_allclose(native, portable, atol=1e-5)


def test_edge_run_obeys_and_records_the_trust(bundles, signing_keys, evil_so, tmp_path, pwned):
    from edgebc.simharness.judge.evaluate import main as run_main

    common = ["--routes", "1", "--workers", "1", "--no-plots", "--max-time-s", "2", "--latency-ms", "0"]
    b = _unsigned_with_lib(bundles["hybrid_gtil"], evil_so, tmp_path / "b")
    assert run_main([str(b), *common, "--out", str(tmp_path / "r1")]) == 0
    assert not pwned.exists()
    prov = json.loads((tmp_path / "r1" / "results.json").read_text())["config"]["bundle_provenance"]
    assert prov["engine"] == "gtil" and prov["signed"] is False and "unsigned" in prov["engine_reason"]
    rc = run_main([str(bundles["hybrid"]), *common, "--trusted-keys", str(signing_keys["public"]),
                   "--out", str(tmp_path / "r2")])
    cfg = json.loads((tmp_path / "r2" / "results.json").read_text())["config"]
    assert rc == 0 and cfg["bundle_provenance"]["engine"] == "tl2cgen" and cfg["bundle_provenance"]["trusted"]
    assert cfg["trusted_keys"] == [str(signing_keys["public"].resolve())]


def test_edge_serve_obeys_the_trust(bundles, signing_keys, evil_so, tmp_path, pwned):
    from edgebc.serve.app import build_parser, create_app

    b = _unsigned_with_lib(bundles["hybrid_gtil"], evil_so, tmp_path / "b")
    assert create_app(b).state.policy.engine == "gtil" and not pwned.exists()
    args = build_parser().parse_args([str(bundles["hybrid"]), "--trusted-keys", str(signing_keys["public"])])
    app = create_app(args.bundle, trusted_keys=args.trusted_keys, allow_native=args.allow_native)
    assert app.state.policy.engine == "tl2cgen" and app.state.policy.trusted
