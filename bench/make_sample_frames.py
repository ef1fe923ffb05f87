"""Regenerate ``profiles/sample_frames.npz``: the path images edge-profile uses when no --images is given.

    .venv/bin/python -m bench.make_sample_frames [--dataset DIR | --source renderer|synthetic] [--n 64]

Source: an edge-collect dataset (``--dataset``, preferred once one exists), else the simulator's
renderer (``edgebc.simharness.world.render.PathRenderer``) on route-like geometry (``--source renderer``,
the default), else the synthetic path images of edgebc.testing.synthpaths (``--source synthetic``).
The source is recorded inside the file and shown in every profile report.
Not a benchmark (no ``bench_`` prefix): ``make bench`` does not run it.
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

from edgebc.runtime.atomic import atomic_write_bytes

OUT = Path(__file__).resolve().parent.parent / "profiles" / "sample_frames.npz"


def frames_from_dataset(path: str, n: int, seed: int) -> tuple[np.ndarray, np.ndarray, str]:
    from edgebc.runtime.dataset import load_dataset

    ds = load_dataset(path)
    # Stratified by action so that every branch of the policy (including stop) is exercised.
    rng = np.random.default_rng(seed)
    idx = np.concatenate([rng.permutation(np.flatnonzero(ds.actions == a))[: n // 4] for a in range(4)])
    return (
        ds.images[idx],
        ds.actions[idx],
        f"edge-collect dataset {Path(path).name} ({len(ds)} frames, {len(idx)} sampled)",
    )


def frames_from_renderer(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, str]:
    """The simulator's own renderer (camera view) on route-like geometry: straights, bends, 90-degree
    turns at a junction ahead, stop points; the scooter slightly off-centre and off-heading as when driving."""
    from edgebc.simharness.world.planner import LOOKAHEAD_SPACING_M
    from edgebc.simharness.world.render import PathRenderer

    rng = np.random.default_rng(seed)
    r = PathRenderer()
    images, actions = [], []
    for i in range(n):
        kind = i % 4  # 0 forward, 1 left, 2 right, 3 stop
        s = np.arange(10) * LOOKAHEAD_SPACING_M + rng.uniform(0.5, 1.5)
        turn_at = rng.uniform(1.0, 6.0)
        sign = {1: 1.0, 2: -1.0}.get(kind, 0.0)
        # Straight up to the junction, then a quarter circle of radius ~4 m (a corner at an intersection).
        radius = rng.uniform(3.0, 6.0)
        heading = np.where(s > turn_at, np.minimum((s - turn_at) / radius, np.pi / 2), 0.0) * sign
        heading += rng.normal(0, 0.03)
        step = np.diff(s, prepend=0.0)
        x = np.cumsum(step * np.cos(heading))
        y = np.cumsum(step * np.sin(heading)) + rng.normal(0, 0.3)
        wps = np.stack([x, y], 1)
        stop = wps[int(rng.integers(2, 6))] if kind == 3 else None
        images.append(r.render(0.0, 0.0, float(rng.normal(0, 0.05)), wps, stop))
        actions.append(kind)
    return (
        np.stack(images),
        np.asarray(actions, np.int64),
        "edgebc.simharness.world.render.PathRenderer (camera view) on route-like geometry (straights, junction "
        "turns, stops)",
    )


def frames_synthetic(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, str]:
    from edgebc.testing.synthpaths import make_arrays

    images, actions = make_arrays(n, seed=seed)
    return images, actions, f"edgebc.testing.synthpaths synthetic path images (seed {seed}); not simulator renders"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", help="edge-collect dataset folder to sample from")
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--source",
        choices=("renderer", "synthetic"),
        default="renderer",
        help="without --dataset: the simulator's renderer, or edgebc.testing.synthpaths",
    )
    args = ap.parse_args(argv)
    ap_source = args.source
    if args.dataset:
        images, actions, source = frames_from_dataset(args.dataset, args.n, args.seed)
    elif ap_source == "renderer":
        images, actions, source = frames_from_renderer(args.n, args.seed)
    else:
        images, actions, source = frames_synthetic(args.n, args.seed)
    assert images.dtype == np.uint8 and images.ndim == 3 and images.any()
    buf = io.BytesIO()
    np.savez_compressed(buf, images=images, actions=actions.astype(np.int64), source=np.array(source))
    atomic_write_bytes(OUT, buf.getvalue()).chmod(0o644)  # package data: readable by everyone
    print(f"wrote {OUT}: {images.shape} from {source}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
