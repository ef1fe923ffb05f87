"""Render a profile report for people: the summary table, profile.md, the latency histogram, the files on disk."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_json, atomic_write_text, staged_dir
from ..tables import markdown_table
from .budget import STAGES


def summary_table(report: dict) -> str:
    """The people-facing table (Markdown, readable in a terminal too)."""
    lat, st, t, m = report["timing"]["latency_ms"], report["timing"]["stages_ms"], report["timing"], report["memory"]
    est = report["estimate"]
    rows = [
        ("measured on", _where_cell(report)),
        ("execution providers", _providers_cell(report.get("execution"))),
        ("load", f"{t['load_ms']:.1f} ms"),
        ("first inference", f"{t['first_inference_ms']:.2f} ms"),
        ("frames timed", f"{lat['n']} in {report['run']['seconds']:.2f} s (warm-up {report['run']['warmup']})"),
        ("latency mean ± std", f"{lat['mean']:.4f} ± {lat['std']:.4f} ms (CoV {lat['cov']:.2f})"),
        ("latency min / max", f"{lat['min']:.4f} / {lat['max']:.4f} ms"),
        ("p50 / p90 / p95", f"{lat['p50']:.4f} / {lat['p90']:.4f} / {lat['p95']:.4f} ms"),
        ("p99 / p99.9", f"{lat['p99']:.4f} / {lat['p99_9']:.4f} ms"),
        ("throughput", f"{lat['fps']:.0f} FPS (single stream)"),
        ("stages (mean)", " / ".join(f"{k} {st[k]['mean']:.4f}" for k in STAGES) + " ms"),
        ("CPU utilisation", f"{100 * t['cpu']['utilisation']:.0f}% of one core"),
        ("peak RSS (policy process)", f"{m['peak_rss_mb']:.1f} MB (pid {m['pid']}, VmHWM)"),
        ("size on disk (loaded)", f"{report['bundle']['size_loaded_bytes'] / 1e6:.3f} MB"),
    ]
    if est:
        rows.append(
            (
                f"ESTIMATED on {report['profile']['name']}",
                f"p50 {est['p50_ms']:.3f} ms, p99 {est['p99_ms']:.3f} ms "
                f"(host x 1/{est['relative_speed']:g}; {est['confidence']} estimate)",
            )
        )
    verdicts = [
        (
            v["budget"],
            f"{v['value']:.3f} {v['unit']}",
            f"{v['limit']:g} {v['unit']}",
            f"{v['margin']:+.3f} {v['unit']} ({v['margin_pct']:+.0f}%)",
            "PASS" if v["pass"] else "FAIL",
            v["basis"],
        )
        for v in report["verdicts"]
    ]
    return "\n\n".join(
        (
            markdown_table(("measure", "value"), rows),
            markdown_table(("budget", "value", "limit", "margin", "verdict", "basis"), verdicts),
        )
    )


def _where_cell(report: dict) -> str:
    h = report["host"]
    if report.get("measured_on") == "DEVICE":
        return f"MEASURED ON DEVICE: {h['machine']}, {h['cpu']} (through `{report['emulation']['prefix']}`)"
    return f"this host ({h['machine']}, {h['cpu']})" + (
        ", latency ESTIMATED for the device" if report["estimate"] else ""
    )


def _providers_cell(execution: dict | None) -> str:
    ex = execution or {"used": ["CPUExecutionProvider"]}
    used = ", ".join(p.removesuffix("ExecutionProvider") for p in ex["used"])
    opts = [o for o in ex.get("provider_options", []) if o]
    par = ex.get("parity")
    extra = f"; options {opts}" if opts else ""
    if par:
        extra += (
            f"; parity {par['agreement']:.4f} on {par['frames']} recorded frames"
            if par.get("checked")
            else "; parity unchecked"
        )
    return used + extra


def render_markdown(report: dict) -> str:
    p, b, e = report["profile"], report["bundle"], report["emulation"]
    lines = [
        f"# edge-profile: {b['name']} on {p['name']}"
        + (" (MEASURED ON DEVICE)" if report.get("measured_on") == "DEVICE" else ""),
        "",
        f"Bundle `{b['path']}` ({b['kind']}, {b['precision']}), profile **{p['name']}** — {p['description']}",
        "",
        f"Engine {b['provenance']['engine']}: {b['provenance']['engine_reason'] or 'onnxruntime only'}; "
        + (f"signed by `{b['provenance']['signer']}`" if b["provenance"]["signed"] else "unsigned")
        + (" (trusted)." if b["provenance"]["trusted"] else "."),
        "",
        f"**Verdict: {'PASS' if report['pass'] else 'FAIL'}**",
        "",
        summary_table(report),
        "",
        "## What was and was not emulated",
        "",
        f"{e['summary']}.",
        "",
        *(f"- emulated: {x}" for x in e["emulated"]),
        *(f"- not emulated: {x}" for x in e["not_emulated"]),
        "",
    ]
    if report["estimate"]:
        lines += [
            f"Latency on the device is an estimate, not a measurement: {report['estimate']['note']}. "
            f"Source: {report['estimate']['source']}.",
            "",
        ]
    lines += [
        "## Budgets",
        "",
        f"- latency: {p['budget']['derivation']}",
        f"- memory: {p['budget']['memory_mb']:g} MB peak RSS",
        f"- size: {p['budget']['model_size_mb']:g} MB on disk",
        f"- why: {p['budget']['rationale']}",
        "",
    ]
    if report["warnings"]:
        lines += ["## Warnings", "", *(f"- {w}" for w in report["warnings"]), ""]
    lines += [
        f"Inputs: {report['inputs']['source']} ({report['inputs']['unique_frames']} distinct frames, cycled). "
        f"Host: {report['host']['cpu']}, onnxruntime {report['host']['onnxruntime']}. Raw samples in profile.json.",
        "",
    ]
    return "\n".join(lines)


def plot_histogram(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.asarray(report["samples_ms"]["total"])
    lat = report["timing"]["latency_ms"]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    # Log-spaced bins on a log axis: a latency tail spans decades, and linear bins hide it.
    lo, hi = max(float(x.min()), 1e-4), max(float(x.max()), 2e-4)
    ax.hist(x, bins=np.geomspace(lo, hi * 1.001, 80), color="#4477aa")
    ax.set_xscale("log")
    for k, c in (("p50", "#228833"), ("p99", "#ee6677")):
        ax.axvline(lat[k], color=c, ls="--", label=f"{k} {lat[k]:.4f} ms")
    est = report["estimate"]
    limit = report["profile"]["budget"]["latency_p99_ms"]
    host_limit = limit * est["relative_speed"] if est else limit
    if host_limit <= hi * 10:
        ax.axvline(
            host_limit, color="k", label=f"p99 budget{' (scaled to this host)' if est else ''} {host_limit:.3f} ms"
        )
    ax.set_yscale("log")
    ax.set_xlabel("latency per frame on this host (ms, log scale)")
    ax.set_ylabel("frames")
    ax.set_title(f"{report['bundle']['name']} — {report['profile']['name']} ({lat['n']} frames)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_report(report: dict, out_dir: str | os.PathLike) -> list[str]:
    """profile.json, profile.md and latency_hist.png, written together or not at all; returns the file names.

    Without matplotlib (the ``reports`` extra) the histogram is left out and the JSON and Markdown still written.
    """
    from ..extras import available

    names = ["profile.json", "profile.md"]
    with staged_dir(out_dir) as tmp:
        atomic_write_json(tmp / "profile.json", report)
        atomic_write_text(tmp / "profile.md", render_markdown(report))
        if available("matplotlib"):
            plot_histogram(report, tmp / "latency_hist.png")
            names.append("latency_hist.png")
    return names
