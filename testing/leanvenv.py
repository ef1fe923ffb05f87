"""A fresh virtual environment holding only the base install (``pip install edgebc``, no extras).

Used by the install test and ``bench.bench_lean``: it proves the runtime's promise that a scooter needs
numpy, onnxruntime and edgebc.runtime (and what they pull in), nothing else. The edgebc wheel is built
from this source tree; its base requirements are fetched with ``pip download`` into a wheel folder
(from pip's cache or the package index) and installed with ``--no-index --find-links`` that folder,
so nothing outside the base requirements can arrive.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: Modules the base install must not make importable.
FORBIDDEN = ("cv2", "matplotlib", "scipy", "treelite", "tl2cgen", "torch", "tqdm", "psutil", "xgboost")


def source_tree() -> Path | None:
    """The edgebc checkout this module sits in, or None in an installed copy (nothing to build from)."""
    return REPO if (REPO / "pyproject.toml").is_file() and (REPO / "runtime").is_dir() else None


def _pip(*args: str, cwd: Path | None = None) -> str:
    cmd = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{r.stdout}\n{r.stderr}")
    return r.stdout


def build_wheel(dest: Path) -> Path:
    """The edgebc wheel of this source tree (no dependencies bundled), built into ``dest``."""
    src = source_tree()
    if src is None:
        raise RuntimeError("not a source checkout: no pyproject.toml beside edgebc.testing")
    dest.mkdir(parents=True, exist_ok=True)
    # Built from a copy: an in-place setuptools build would leave build/ and *.egg-info in the checkout.
    work = dest / "src"
    shutil.rmtree(work, ignore_errors=True)
    shutil.copytree(src, work, ignore=shutil.ignore_patterns(".venv", ".git", "build", "*.egg-info", "__pycache__",
                                                             "tests", "bench", "demo-out", ".pytest_cache"))
    _pip("wheel", "--no-deps", "--no-build-isolation", "-w", str(dest), str(work))
    shutil.rmtree(work)
    return next(dest.glob("edgebc-*.whl"))


def make_lean_venv(where: Path, wheels: Path) -> Path:
    """A venv at ``where`` with the base install only; returns its python. ``wheels`` caches the downloaded wheels."""
    wheel = build_wheel(wheels / "edgebc")
    for stale in wheels.glob("edgebc-*.whl"):  # pip download would reuse an older build's wheel (and its deps)
        stale.unlink()
    # The base requirements of the built wheel, resolved by pip, as wheels only (nothing compiled here).
    _pip("download", "--only-binary", ":all:", "-d", str(wheels), str(wheel))
    venv.EnvBuilder(with_pip=False, clear=True).create(where)
    py = where / "bin" / "python"
    _pip("--python", str(py), "install", "--no-index", "--find-links", str(wheels), str(wheel))
    return py


def installed_bytes(where: Path) -> int:
    """Bytes of every file in the venv (site-packages and all), links not followed."""
    total = 0
    for root, _dirs, files in os.walk(where):
        for f in files:
            p = Path(root) / f
            if not p.is_symlink():
                total += p.stat().st_size
    return total


def distributions(py: Path) -> dict[str, str]:
    """name -> version of what is installed in the venv of ``py``."""
    code = (
        "import importlib.metadata as m, json; "
        "print(json.dumps({d.metadata['Name']: d.version for d in m.distributions()}))"
    )
    import json

    return json.loads(subprocess.run([str(py), "-c", code], capture_output=True, text=True, check=True).stdout)


#: Run by the venv's python with a bundle path: import, load, act once; print the figures as JSON.
PROBE = r"""
import importlib.util, json, sys, time
t0 = time.perf_counter()
import numpy as np
import edgebc.runtime as rt
policy = rt.load(sys.argv[1], threads=1)
t1 = time.perf_counter()
img = np.zeros(policy.spec.shape, np.uint8)
img[:, policy.spec.width // 2] = 255
d = policy.act(img)
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM"))
print(json.dumps({
    "import_and_load_s": t1 - t0,
    "action": d.action,
    "probs": [float(p) for p in d.probs],
    "engine": getattr(policy.backend, "engine", "onnxruntime"),
    "providers": policy.providers,
    "peak_rss_mb": hwm / 1024,
    "importable": [m for m in sys.argv[2].split(",") if importlib.util.find_spec(m) is not None],
    "loaded": sorted(m for m in sys.argv[2].split(",") if m in sys.modules),
}))
"""


def probe(py: Path, bundle: Path, trusted_key: Path | None = None) -> dict:
    """Load ``bundle`` and act once in the venv of ``py`` (environment cleared but PATH and, given one, the
    trusted key in $EDGEBC_TRUSTED_KEYS); returns PROBE's figures."""
    import json

    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "OMP_NUM_THREADS": "1"}
    if trusted_key is not None:
        env["EDGEBC_TRUSTED_KEYS"] = str(trusted_key)
    r = subprocess.run([str(py), "-c", PROBE, str(bundle), ",".join(FORBIDDEN)], capture_output=True, text=True,
                       env=env, cwd="/")
    if r.returncode != 0:
        raise RuntimeError(f"the lean venv could not act on {bundle}:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout)
