"""``edge-profile compare A.json B.json ...``: profile reports side by side, across bundles and devices, and one plot.

Each row says where its figures come from: this host, this host with the latency ESTIMATED for the
device, or MEASURED ON DEVICE, so figures of different kinds are never mistaken for each other.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Sequence

from ..atomic import atomic_write_json, atomic_write_text, staged_dir
from ..cli import ArgumentParser
from ..errors import ProfileError
from ..extras import available
from ..outputs import OutputKind, check_output_dir

COMPARE_FORMAT = "edgebc.profile-compare"
#: compare.json marks a folder this command wrote, so a later run may replace it and nothing else.
COMPARE_OUTPUT = OutputKind("profile comparison", "compare.json", COMPARE_FORMAT)

COLUMNS = (
    "report",
    "bundle",
    "profile",
    "figures",
    "providers",
    "p50 ms",
    "p99 ms",
    "peak RSS MB",
    "size MB",
    "verdict",
)


def read_report(path: str | Path) -> dict:
    p = Path(path)
    if p.is_dir():
        p = p / "profile.json"
    try:
        r = json.loads(p.read_text())
    except FileNotFoundError:
        raise ProfileError(f"profile report not found: {p}") from None
    except (ValueError, UnicodeDecodeError):
        raise ProfileError(f"{p} is not a profile report (not JSON)") from None
    if not isinstance(r, dict) or r.get("format") != "edgebc.profile":
        raise ProfileError(f"{p} is not an edge-profile report (no format 'edgebc.profile')")
    r["_path"] = str(p)
    return r


def where(r: dict) -> str:
    if r.get("measured_on") == "DEVICE":
        return f"MEASURED ON DEVICE ({r['host']['machine']})"
    return f"ESTIMATED from {r['host']['machine']} host" if r.get("estimate") else f"this host ({r['host']['machine']})"


def row(r: dict) -> dict:
    """The figures compared, the latency the verdict used (the estimate where there is one)."""
    lat, est = r["timing"]["latency_ms"], r.get("estimate")
    return {
        "report": r["_path"],
        "bundle": f"{r['bundle']['name']} ({r['bundle']['kind']}, {r['bundle']['precision']})",
        "profile": r["profile"]["name"],
        "figures": where(r),
        "providers": ",".join(p.removesuffix("ExecutionProvider") for p in r.get("execution", {}).get("used", ["CPU"])),
        "p50 ms": est["p50_ms"] if est else lat["p50"],
        "p99 ms": est["p99_ms"] if est else lat["p99"],
        "peak RSS MB": r["memory"]["peak_rss_mb"],
        "size MB": r["bundle"]["size_loaded_bytes"] / 1e6,
        "verdict": "PASS" if r["pass"] else "FAIL",
    }


def table(rows: list[dict]) -> str:
    def cell(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    out = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    out += ["| " + " | ".join(cell(r[c]) for c in COLUMNS) + " |" for r in rows]
    return "\n".join(out)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels = [f"{r['bundle'].split(' ')[0]}\n{r['profile']}\n{r['figures'].split(' (')[0]}" for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(5, 1.8 * len(rows)), 4), dpi=100)
    ax.bar(x - 0.2, [r["p50 ms"] for r in rows], 0.4, label="p50", color="#4477aa")
    ax.bar(x + 0.2, [r["p99 ms"] for r in rows], 0.4, label="p99", color="#ee6677")
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_yscale("log")
    ax.set_ylabel("latency per frame (ms, log scale)")
    ax.set_title("edge-profile compare")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: Sequence[str]) -> int:
    ap = ArgumentParser(prog="edge-profile compare", description=__doc__.split("\n\n")[0])
    ap.add_argument("reports", nargs="+", help="profile.json files (or the folders edge-profile wrote)")
    ap.add_argument("--out", default="profile-compare", help="folder for compare.json, compare.md and compare.png")
    ap.add_argument("--force", action="store_true", help="replace an --out folder that is not a comparison")
    args = ap.parse_args(argv)
    check_output_dir(args.out, COMPARE_OUTPUT, inputs=args.reports, force=args.force)
    rows = [row(read_report(p)) for p in args.reports]
    text = table(rows)
    written = ["compare.json", "compare.md"]
    with staged_dir(args.out) as tmp:
        atomic_write_json(tmp / "compare.json", {"format": COMPARE_FORMAT, "format_version": 1, "rows": rows})
        atomic_write_text(tmp / "compare.md", "# edge-profile compare\n\n" + text + "\n")
        if available("matplotlib"):
            plot(rows, tmp / "compare.png")
            written.append("compare.png")
    print(text)
    if "compare.png" not in written:
        print("note: no compare.png (matplotlib missing: pip install 'edgebc[reports]')", file=sys.stderr)
    print(f"wrote {args.out}/{', '.join(written)}")
    return 0
