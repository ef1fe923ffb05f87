"""What a DAgger round's data holds that the expert's own did not: the label mix, the share of frames standing
still and how often their labels flip, and, on the student's own steps, how often it disagreed with its teacher
(and, standing, whether it stopped where the teacher went).

    python -m bench.dagger_states DATA[=LABEL] [DATA[=LABEL] ...] --name NAME

Each DATA is an edge-collect folder: the expert's (edge-collect) or a round's (edge-dagger's ``round-K/data``,
whose ``driver`` and ``policy_action`` columns say who drove and what the student chose). Writes
``bench/results/NAME.{json,md}``.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from bench.common import write_markdown, write_result
from edgebc.runtime.actions import ACTIONS, Action

#: Slower than this (m/s) a frame is standing still.
STANDING_MPS = 0.1


def figures(ds) -> dict:
    """The figures of one dataset (``edgebc.runtime.dataset.Dataset``)."""
    lab, ctx = np.asarray(ds.actions), ds.context
    stand = np.asarray(ctx["speed"], float) < STANDING_MPS
    ep = np.asarray(ctx["episode"])
    pairs = (ep[1:] == ep[:-1]) & stand[1:] & stand[:-1]
    out = {"frames": int(len(lab)), "stop_share": float(np.mean(lab == Action.STOP)),
           "standing_share": float(stand.mean()),
           "stop_share_standing": float(np.mean(lab[stand] == Action.STOP)) if stand.any() else None,
           "label_flips_standing": float(np.mean(lab[1:][pairs] != lab[:-1][pairs])) if pairs.any() else None}
    if "driver" in ctx and "policy_action" in ctx:
        own = np.asarray(ctx["driver"]) == "policy"
        chose = np.asarray(ctx["policy_action"])
        differ = np.asarray(ACTIONS)[lab] != chose
        out |= {"student_share": float(own.mean()),
                "disagreement_own_steps": float(differ[own].mean()) if own.any() else None,
                "disagreement_standing": float(differ[stand].mean()) if stand.any() else None,
                "student_stops_teacher_goes_standing": float(np.mean(chose[stand & differ] == "stop"))
                if (stand & differ).any() else None}
    return out


def markdown(rows: dict[str, dict]) -> str:
    cols = [("frames", "frames", "d"), ("stop_share", "stop", ".3f"), ("standing_share", "standing", ".3f"),
            ("stop_share_standing", "stop when standing", ".3f"), ("label_flips_standing", "flips when standing",
                                                                   ".3f"),
            ("disagreement_own_steps", "student ≠ teacher, its steps", ".3f"),
            ("disagreement_standing", "student ≠ teacher, standing", ".3f"),
            ("student_stops_teacher_goes_standing", "of those, student stops", ".2f")]
    lines = ["| data | " + " | ".join(c[1] for c in cols) + " |", "|---|" + "---:|" * len(cols)]
    for label, f in rows.items():
        cells = ["-" if f.get(k) is None else format(f[k], spec) for k, _, spec in cols]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from edgebc.runtime.dataset import DatasetError, load_dataset

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", nargs="+", metavar="DATA[=LABEL]", help="edge-collect folders, each with a label")
    ap.add_argument("--name", required=True, help="results/NAME.json and NAME.md")
    a = ap.parse_args(argv)
    rows = {}
    for arg in a.data:
        path, _, label = arg.partition("=")
        try:
            rows[label or path] = figures(load_dataset(path, progress=False)) | {"path": path}
        except (DatasetError, OSError, KeyError, ValueError) as e:
            print(f"dagger_states: cannot read {path}: {e}", file=sys.stderr)
            return 2
    md = markdown(rows)
    print(md, end="")
    write_result(a.name, {"rows": rows})
    write_markdown(a.name, md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
