"""Batch augmentations for path images, applied to raw 0..255 float batches during training only.

Every default transform keeps the label true. The expert's label is a pixel-exact function of the
image (stop if any pixel is 128; else left/right when the path's median column in the look-ahead
row is more than ~2.75 px off centre), so the defaults are the transforms that provably keep it:
a horizontal flip with left/right swapped (exact: the rule is mirror-symmetric; frames with no
path in view, labelled from the route geometry instead, are not flipped) and line-thickness
jitter along rows (1x3 dilation/erosion: the median column of a row does not move), and a
stop disc pasted at a random place with the label set to stop (exact: any 128 pixel means stop,
and the renderer too draws the disc over the path). The paste is there for coverage: an expert
that brakes the instant the disc appears halts 0.75-1.2 m before the line, so in its data the disc
never sits below row 44 of 64 (and stop-sign frames are 0.3 % of a make-demo dataset). A policy
whose action lands 45-100 ms late is still rolling when the disc reaches those rows; trained
without the paste it read them as go and ran 44 % of stop signs on all-controlled towns at 100 ms.
Rotations, shifts, square dilation, pixel dropout and speckle are available but off: on an
edge-collect dataset they changed the expert's label on 4.0% (1 degree rotation), 5.6% (2 px
vertical shift), 3.3% (3x3 dilation), 1.4% (5% dropout) and 2.1% (speckle) of frames, which caps
accuracy below the 0.99 target. Nearest-neighbour sampling keeps pixels on {0, 128, 255}.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from edgebc.runtime.actions import Action
from edgebc.runtime.cli import float_in
from edgebc.runtime.imagespec import PATH_VALUE, STOP_VALUE

_P = {"range": float_in(0, 1)}  # a probability or a fraction of pixels


@dataclass
class AugmentConfig:
    enabled: bool = field(default=True, metadata={"flag": "--no-augment", "help": "train on the frames as they are"})
    p_hflip: float = field(default=0.5, metadata={  # mirror and swap left/right
        "flag": "--hflip", "help": "probability of a mirrored frame with left/right swapped", **_P})
    p_thicken: float = field(default=0.3, metadata=_P)  # dilation of the drawn path with ``thickness_kernel``
    p_thin: float = field(default=0.2, metadata=_P)  # erosion, skipped where it would erase most of a thin path
    thickness_kernel: tuple[int, int] = (1, 3)  # rows x cols; (3, 3) also thickens vertically
    max_rotate_deg: float = field(default=0.0, metadata={"range": float_in(0, 180)})  # about the bottom-centre
    max_shift_x_px: float = field(default=0.0, metadata={"range": float_in(0)})  # moves the path in the look-ahead row
    max_shift_y_px: float = field(default=0.0, metadata={"range": float_in(0)})  # changes which part of it is there
    p_dropout: float = field(default=0.0, metadata=_P)  # images that get pixel dropout
    dropout_rate: float = field(default=0.05, metadata=_P)  # fraction of pixels blacked out in those
    p_speckle: float = field(default=0.0, metadata=_P)
    speckle_rate: float = field(default=0.003, metadata=_P)  # fraction of pixels lit white in those
    p_stop_disc: float = field(default=0.1, metadata={  # frames that get a stop disc pasted, label -> stop
        "flag": "--stop-disc", "help": "probability of a frame with a stop disc pasted at a random place "
        "(labelled stop): covers the disc low in the frame, where a late-acting policy meets it", **_P})

    def __post_init__(self) -> None:
        self.thickness_kernel = tuple(int(k) for k in self.thickness_kernel)  # a list after a JSON round trip


def augment_batch(
    x: torch.Tensor, y: torch.Tensor, cfg: AugmentConfig, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Return augmented copies of ``x`` (N x 1 x H x W, raw 0..255) and its labels ``y``."""
    if not cfg.enabled:
        return x, y
    n = x.shape[0]
    u = lambda *shape: torch.rand(*shape, generator=gen)  # noqa: E731

    if cfg.max_rotate_deg or cfg.max_shift_x_px or cfg.max_shift_y_px:
        x = _affine(x, cfg, u)

    # Line thickness: dilate some images, erode others where the path survives it.
    k = tuple(cfg.thickness_kernel)
    pad = (k[0] // 2, k[1] // 2)
    thick = (u(n) < cfg.p_thicken).view(n, 1, 1, 1)
    x = torch.where(thick, F.max_pool2d(x, k, 1, pad), x)
    thin_mask = (u(n) < cfg.p_thin).view(n, 1, 1, 1) & ~thick
    if thin_mask.any():
        eroded = -F.max_pool2d(-x, k, 1, pad)
        lit = (x > 0).flatten(1).sum(1)
        survives = ((eroded > 0).flatten(1).sum(1) >= 0.4 * lit).view(n, 1, 1, 1)
        x = torch.where(thin_mask & survives, eroded, x)

    if cfg.p_dropout or cfg.p_speckle:
        # One uniform draw per pixel serves both: low values drop, high values speckle.
        r = u(*x.shape)
        drop = (u(n) < cfg.p_dropout).view(n, 1, 1, 1) & (r < cfg.dropout_rate)
        speck = (u(n) < cfg.p_speckle).view(n, 1, 1, 1) & (r > 1 - cfg.speckle_rate)
        x = x.masked_fill(drop, 0.0).masked_fill(speck, float(PATH_VALUE))

    if cfg.p_stop_disc > 0:
        x, y = _paste_stop_disc(x, y, u(n) < cfg.p_stop_disc, gen)

    if cfg.p_hflip > 0:
        # A frame with no path in view is the one case where the expert's label does not come from
        # the image: it steers by the route geometry, and in right-hand traffic the path leaves the
        # view only in tight right turns. Mirroring such a frame would pair one empty image with
        # both left and right (a learned coin toss, seen in closed loop), so it is never flipped.
        flip = (u(n) < cfg.p_hflip) & (x == PATH_VALUE).flatten(1).any(1)
        x = torch.where(flip.view(n, 1, 1, 1), x.flip(-1), x)
        swapped = y.clone()
        swapped[y == Action.LEFT] = Action.RIGHT
        swapped[y == Action.RIGHT] = Action.LEFT
        y = torch.where(flip, swapped, y)
    return x, y


def stop_disc_radius(width: int) -> int:
    """The stop disc's radius in pixels for a frame ``width`` wide: the path renderer's rule."""
    return max(2, round(3 * width / 64))


def stop_disc_stencil(width: int) -> torch.Tensor:
    """The filled disc the renderer draws (OpenCV, 8-connected), as a boolean (2r+1) x (2r+1) mask."""
    import cv2
    import numpy as np

    r = stop_disc_radius(width)
    m = np.zeros((2 * r + 1, 2 * r + 1), np.uint8)
    cv2.circle(m, (r, r), r, 1, -1, cv2.LINE_8)
    return torch.from_numpy(m.astype(bool))


def _paste_stop_disc(x: torch.Tensor, y: torch.Tensor, chosen: torch.Tensor, gen: torch.Generator):
    """Draw a stop disc, centre uniform over the frame (kept inside it, as the renderer keeps it), on the
    chosen frames and label them stop."""
    idx = torch.nonzero(chosen).flatten()
    if not len(idx):
        return x, y
    _, _, h, w = x.shape
    st = stop_disc_stencil(w)
    d = st.shape[0]
    if d > min(h, w):
        return x, y
    x, y = x.clone(), y.clone()
    top = torch.randint(0, h - d + 1, (len(idx),), generator=gen)
    left = torch.randint(0, w - d + 1, (len(idx),), generator=gen)
    for i, t, c in zip(idx.tolist(), top.tolist(), left.tolist()):
        patch = x[i, 0, t : t + d, c : c + d]
        patch[st] = float(STOP_VALUE)
    y[idx] = int(Action.STOP)
    return x, y


def _affine(x: torch.Tensor, cfg: AugmentConfig, u) -> torch.Tensor:
    """A small rotation about the bottom-centre plus a small shift, one affine grid for the batch."""
    n, _, h, w = x.shape
    ang = (u(n) * 2 - 1) * math.radians(cfg.max_rotate_deg)
    tx = (u(n) * 2 - 1) * cfg.max_shift_x_px * 2 / w
    ty = (u(n) * 2 - 1) * cfg.max_shift_y_px * 2 / h
    cos, sin = torch.cos(ang), torch.sin(ang)
    cy = 1.0  # pivot at the bottom edge in normalised coords
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0], theta[:, 0, 1] = cos, -sin
    theta[:, 1, 0], theta[:, 1, 1] = sin, cos
    theta[:, 0, 2] = sin * cy + tx
    theta[:, 1, 2] = cy - cos * cy + ty
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    # Border padding: a path that meets the bottom edge still meets it after a shift up.
    x = F.grid_sample(x, grid, mode="nearest", padding_mode="border", align_corners=False)
    return x
