"""`make bench`: run every bench/bench_*.py in its own process and list the JSON files they wrote.

Pass module names to run a subset (``python -m bench sim runtime``) and ``--quick`` for a smoke run; with one
name, any other options go to that benchmark (``python -m bench robustness --bundle bc=DIR --routes 10``).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent


def main(argv: list[str]) -> int:
    mods = sorted(p.stem for p in HERE.glob("bench_*.py"))
    p = argparse.ArgumentParser(prog="python -m bench", description=__doc__.split("\n\n")[0])
    p.add_argument("names", nargs="*", metavar="NAME",
                   help=f"benchmarks to run (default: all): {', '.join(m.removeprefix('bench_') for m in mods)}")
    p.add_argument("--quick", action="store_true", help="smoke runs, written to results/<name>_quick.json")
    args, extra = p.parse_known_args(argv)
    if extra and len(args.names) != 1:
        p.error(f"options for one benchmark ({' '.join(extra)}) need exactly one NAME")
    wanted = {n: f"bench_{n.removeprefix('bench_')}" for n in args.names}  # "sim" and "bench_sim" alike
    unknown = [n for n, m in wanted.items() if m not in mods]
    if unknown:
        p.error(f"unknown benchmark(s): {', '.join(unknown)}")
    if wanted:
        mods = [m for m in mods if m in wanted.values()]
    failed = []
    for m in mods:
        print(f"== bench.{m}", flush=True)
        rc = subprocess.call([sys.executable, "-m", f"bench.{m}", *(["--quick"] if args.quick else []), *extra])
        if rc:
            failed.append(m)
    print("results:", *sorted(str(p) for p in (HERE / "results").glob("*.json")), sep="\n  ")
    if failed:
        print("failed:", ", ".join(failed), file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
