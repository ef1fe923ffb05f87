"""Synthetic path images with known labels, for fast tests of training, export, runtime and serving.

Not the simulator: a cheap stand-in that looks like its output (a white polyline from the bottom
centre curving left, right or straight; a grey stop disc ahead for 'stop').
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from edgebc.runtime.actions import Action
from edgebc.runtime.dataset import DatasetWriter


def path_image(action: int, rng: np.random.Generator, size: int = 64) -> np.ndarray:
    img = np.zeros((size, size), np.uint8)
    s = size / 64.0
    x0 = size / 2 + rng.uniform(-4, 4) * s
    bend = {Action.FORWARD: 0.0, Action.LEFT: -1.0, Action.RIGHT: 1.0, Action.STOP: 0.0}[Action(action)]
    curve = bend * rng.uniform(14, 26) * s + (rng.uniform(-3, 3) * s if bend == 0 else 0.0)
    n = 10
    ys = np.linspace(size - 1, size * rng.uniform(0.25, 0.4), n)
    ts = np.linspace(0, 1, n)
    xs = x0 + curve * ts**2
    pts = np.stack([xs, ys], 1).round().astype(np.int32)
    cv2.polylines(img, [pts], False, 255, max(1, int(round(rng.integers(1, 3) * s))))
    if action == Action.STOP:
        k = int(rng.integers(3, 7))
        cv2.circle(img, tuple(int(v) for v in pts[k]), max(2, int(4 * s)), 128, -1)
    return img


def make_arrays(n: int, seed: int = 0, size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    actions = np.arange(n) % 4
    rng.shuffle(actions)
    images = np.stack([path_image(int(a), rng, size) for a in actions])
    return images, actions.astype(np.int64)


def write_dataset(out: str | Path, n: int = 400, seed: int = 0, episodes: int = 8, size: int = 64) -> Path:
    """A dataset folder in the edge-collect format with ``episodes`` episodes of consecutive frames."""
    images, actions = make_arrays(n, seed, size)
    per = max(1, n // episodes)
    with DatasetWriter(out, meta={"source": "tests.synthpaths", "seed": seed}) as w:
        for i, (img, a) in enumerate(zip(images, actions)):
            w.add(img, int(a), episode=i // per, route=i // per, town_seed=seed, step=i % per, t=0.1 * (i % per),
                  x=0.0, y=0.0, yaw=0.0, speed=0.0)
    return Path(out)
