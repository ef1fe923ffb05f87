"""edge-collect throughput: wall time for 20,000 labelled frames on 2 cores (``--quick``: 2,000).

    python -m bench.bench_collect [--quick] [--workers 2]
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from bench.common import write_result
from edgebc.simharness.collect import collect


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2,000 frames instead of 20,000")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    frames = 2000 if args.quick else 20000
    tmp = Path(tempfile.mkdtemp(prefix="bench_collect."))
    try:
        t0 = time.perf_counter()
        meta = collect(str(tmp / "ds"), frames=frames, town_seeds=list(range(4)), workers=args.workers, seed=0,
                       show_progress=False)
        wall = time.perf_counter() - t0
        size_mb = sum(f.stat().st_size for f in (tmp / "ds").rglob("*") if f.is_file()) / 2**20
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    result = {"quick": args.quick, "frames": meta["frames"], "workers": args.workers, "wall_s": round(wall, 2),
              "frames_per_s": round(meta["frames"] / wall, 1), "target": "20000 frames in < 120 s on 2 cores",
              "projected_20k_s": round(20000 / (meta["frames"] / wall), 1), "dataset_mb": round(size_mb, 1),
              "episodes": meta["episodes"], "terminations": meta["terminations"], "class_counts": meta["class_counts"]}
    print(f"edge-collect: {meta['frames']} frames in {wall:.1f} s with {args.workers} workers "
          f"({result['frames_per_s']} frames/s; 20k projected {result['projected_20k_s']} s)")
    write_result("collect", result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
