"""The base install on a fresh venv: installed size, import + load time, peak RSS of a process that acts.

Targets: <= 200 MB installed (``pip install edgebc``, no extras, into a fresh venv), import + load of an
int8 bundle <= 0.3 s, peak RSS (VmHWM) of a process that loads an int8 bundle and acts <= 64 MB.
The bundles are the torch-free toy bundles (edgebc.testing.toybundle): an int8 QDQ graph and a hybrid
one with a compiled tree library. Each figure is the median of ``--runs`` fresh processes, with the
breakdown of the RSS (numpy + onnxruntime imports alone) so the floor is visible.

    python -m bench.bench_lean [--quick] [--runs 7]
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench.common import write_result

TARGETS = {"installed_mb": 200.0, "import_and_load_s": 0.3, "peak_rss_mb": 64.0}

#: The floor: what `import numpy, onnxruntime` alone costs in the same venv.
FLOOR = r"""
import time
t = time.perf_counter()
import numpy, onnxruntime
dt = time.perf_counter() - t
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM"))
print(dt, hwm / 1024)
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_lean", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 runs instead of --runs")
    ap.add_argument("--runs", type=int, default=7, help="fresh processes per figure (median reported)")
    args = ap.parse_args(argv)
    runs = 3 if args.quick else args.runs

    from edgebc.testing.leanvenv import distributions, installed_bytes, make_lean_venv, probe
    from edgebc.testing.toybundle import sign_toy_bundle, write_toy_hybrid_bundle, write_toy_int8_bundle

    with tempfile.TemporaryDirectory(prefix="bench-lean-") as tmp:
        tmp = Path(tmp)
        py = make_lean_venv(tmp / "venv", tmp / "wheels")
        size = installed_bytes(tmp / "venv")
        site_bytes = installed_bytes(next((tmp / "venv" / "lib").glob("python*/site-packages")))
        dists = distributions(py)
        bundles = {"int8": write_toy_int8_bundle(tmp / "int8"), "hybrid_compiled": write_toy_hybrid_bundle(tmp / "h")}
        # Signed and trusted, as a deployed hybrid bundle is: its compiled library runs (through ctypes).
        key = sign_toy_bundle(bundles["hybrid_compiled"], tmp / "keys")
        per = {}
        for name, b in bundles.items():
            rs = [probe(py, b, trusted_key=key) for _ in range(runs)]
            per[name] = {
                "import_and_load_s": float(np.median([r["import_and_load_s"] for r in rs])),
                "peak_rss_mb": float(np.median([r["peak_rss_mb"] for r in rs])),
                "engine": rs[0]["engine"],
                "heavy_importable": rs[0]["importable"],
                "runs": runs,
            }
        floor = [
            [float(v) for v in subprocess.run([str(py), "-c", FLOOR], capture_output=True, text=True,
                                              check=True, env={"PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"},
                                              cwd="/").stdout.split()]
            for _ in range(runs)
        ]
    measured = {
        "installed_mb": size / 1e6,
        "import_and_load_s": per["int8"]["import_and_load_s"],
        "peak_rss_mb": per["int8"]["peak_rss_mb"],
    }
    result = {
        "quick": args.quick,
        "method": "fresh venv (python -m venv, no pip inside), `pip install edgebc` from wheels only; every figure "
        "the median of fresh processes with only PATH and OMP_NUM_THREADS=1 in the environment",
        "installed": {"bytes": size, "site_packages_bytes": site_bytes,
                      "distributions": dists},
        "bundles": per,
        "floor_numpy_onnxruntime": {"import_s": float(np.median([f[0] for f in floor])),
                                    "peak_rss_mb": float(np.median([f[1] for f in floor]))},
        "targets": {k: {"value": measured[k], "target": f"<= {v:g}", "pass": measured[k] <= v}
                    for k, v in TARGETS.items()},
    }
    write_result("lean", result)
    for k, t in result["targets"].items():
        print(f"{k}: {t['value']:.3f} ({t['target']}) {'PASS' if t['pass'] else 'FAIL'}")
    print(f"floor (import numpy, onnxruntime): {result['floor_numpy_onnxruntime']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
