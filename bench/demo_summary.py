"""The last step of `make demo`: one summary of the pipeline's outputs (accuracy, latency, closed loop).

Usage: python -m bench.demo_summary DEMO_DIR   (reads run/metrics.json, profile/profile.json,
closed-loop/results.json written by the steps before it).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def _safety_line(agg: dict) -> str:
    """At-fault collisions by class, near misses per km and the worst TTC ('-' in results without them)."""
    by_class = agg.get("collisions_at_fault_by_class") or {}
    s = agg.get("safety") or {}
    fault = ", ".join(f"{k} {n}" for k, n in by_class.items()) or "-"
    near = s.get("near_misses_per_km")
    ttc = s.get("ttc_min_s")
    return (f"at fault: {fault}; near misses {'-' if near is None else f'{near:.2f}'} / km; "
            f"min TTC {'-' if ttc is None else f'{ttc:.1f} s'}")


def summary(demo: Path) -> str:
    m = json.loads((demo / "run" / "metrics.json").read_text())
    p = json.loads((demo / "profile" / "profile.json").read_text())
    r = json.loads((demo / "closed-loop" / "results.json").read_text())["aggregate"]
    lat = p["timing"]["latency_ms"]
    size = next(v["value"] for v in p["verdicts"] if v["budget"] == "model_size_mb")
    rows = [
        (
            "offline: held-out-route test accuracy",
            f"{m['test']['accuracy'] * 100:.2f} %  (weighted F1 {m['test']['weighted']['f1']:.4f}, {m['test']['n']} "
            "frames)",
        ),
        (
            "model",
            f"{m['backbone']} + {m['head']}, {m['params']:,} parameters, "
            + (f"pretrained from {m['pretrained']}" if m["pretrained"] else "trained from scratch"),
        ),
        (
            "bundle latency p50 / p99",
            f"{lat['p50']:.3f} / {lat['p99']:.3f} ms  ({p['profile']['name']}, {p['emulation']['threads_used']} "
            "threads)",
        ),
        ("policy process peak RSS / size", f"{p['memory']['peak_rss_mb']:.1f} MB / {size * 1000:.0f} kB"),
        (
            "closed loop: success rate",
            f"{r['success_rate_pct']:.1f} %  over {r['episodes']} held-out routes, {r['km_driven']:.1f} km",
        ),
        (
            "closed loop: driving score / completion",
            f"{r['driving_score_mean']:.1f} / {r['completion_mean_pct']:.1f} %",
        ),
        (
            "closed loop: collisions / infractions",
            f"{r['collisions']} / {r['infractions']} (red light {r['red_lights']}, stop sign {r['stop_signs']})",
        ),
        ("closed loop: safety", _safety_line(r)),
    ]
    w = max(len(k) for k, _ in rows)
    lines = [f"edgebc demo — outputs in {demo}/", ""]
    lines += [f"  {k:<{w}}  {v}" for k, v in rows]
    lines += [
        "",
        f"  dataset {demo}/data  run {demo}/run  bundle {demo}/bundle  profile {demo}/profile  closed loop "
        f"{demo}/closed-loop",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python -m bench.demo_summary DEMO_DIR")
    print(summary(Path(sys.argv[1])))
