"""Augmentations keep path images looking rendered and labels true."""
from __future__ import annotations

import torch

from edgebc.bc.augment import AugmentConfig, augment_batch
from edgebc.runtime.actions import Action


def _batch():
    from edgebc.testing.synthpaths import make_arrays

    im, a = make_arrays(64, seed=5)
    return torch.from_numpy(im).float().unsqueeze(1), torch.from_numpy(a)


def test_pixels_stay_on_the_rendered_values_and_paths_survive():
    x, y = _batch()
    # Every transform on, the label-changing ones included.
    cfg = AugmentConfig(max_rotate_deg=5, max_shift_x_px=2, max_shift_y_px=2, p_dropout=0.5, p_speckle=0.5, p_hflip=0)
    xa, ya = augment_batch(x, y, cfg, torch.Generator().manual_seed(0))
    assert set(torch.unique(xa).tolist()) <= {0.0, 128.0, 255.0}
    assert torch.equal(ya, y) and not torch.equal(xa, x)
    assert ((xa > 0).flatten(1).sum(1) > 0.3 * (x > 0).flatten(1).sum(1)).all()
    stop = y == Action.STOP  # the stop disc is still there
    assert ((xa[stop] == 128).flatten(1).sum(1) > 10).all()


def test_disabled_is_identity_and_seeded():
    x, y = _batch()
    xa, _ = augment_batch(x, y, AugmentConfig(enabled=False), torch.Generator())
    assert torch.equal(xa, x)
    a, _ = augment_batch(x, y, AugmentConfig(), torch.Generator().manual_seed(3))
    b, _ = augment_batch(x, y, AugmentConfig(), torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


def test_hflip_swaps_left_and_right():
    x, y = _batch()
    cfg = AugmentConfig(
        max_rotate_deg=0, max_shift_y_px=0, p_thicken=0, p_thin=0, p_dropout=0, p_speckle=0, p_hflip=1.0
    )
    xa, ya = augment_batch(x, y, cfg, torch.Generator().manual_seed(0))
    assert torch.equal(xa, x.flip(-1))
    swap = {
        Action.FORWARD: Action.FORWARD,
        Action.STOP: Action.STOP,
        Action.LEFT: Action.RIGHT,
        Action.RIGHT: Action.LEFT,
    }
    assert ya.tolist() == [int(swap[Action(int(v))]) for v in y]


def test_frames_with_no_path_in_view_are_never_mirrored():
    # The expert labels an empty frame from the route geometry (right, in a tight right turn);
    # a mirrored copy labelled left would make the same empty image mean both.
    x, y = _batch()
    x[:8] = 0
    y[:8] = Action.RIGHT
    cfg = AugmentConfig(p_thicken=0, p_thin=0, p_hflip=1.0)
    _, ya = augment_batch(x, y, cfg, torch.Generator().manual_seed(0))
    assert (ya[:8] == Action.RIGHT).all()
    assert (ya[8:][y[8:] == Action.LEFT] == Action.RIGHT).all()  # frames with a path still flip


def _row_offsets(img):
    """Median lit column minus the centre, for every row with path pixels: what the expert steers by."""
    import numpy as np

    return {
        r: float(np.median(np.flatnonzero(img[r] == 255))) - (img.shape[1] - 1) / 2
        for r in range(img.shape[0])
        if (img[r] == 255).any()
    }


def test_default_augmentations_keep_what_the_label_is_made_of():
    x, y = _batch()
    xa, ya = augment_batch(x, y, AugmentConfig(), torch.Generator().manual_seed(4))
    for i in range(len(x)):
        a, b = x[i, 0].numpy(), xa[i, 0].numpy()
        assert (a == 128).any() == (b == 128).any()  # the stop disc neither appears nor vanishes
        ra, rb = _row_offsets(a), _row_offsets(b)
        common = set(ra) & set(rb)
        assert len(common) >= 0.8 * len(ra)
        flipped = all(rb[r] == -ra[r] for r in common) and any(ra[r] != 0 for r in common)
        assert flipped or all(rb[r] == ra[r] for r in common)
        swap = {int(Action.LEFT): int(Action.RIGHT), int(Action.RIGHT): int(Action.LEFT)}
        assert int(ya[i]) == (swap.get(int(y[i]), int(y[i])) if flipped else int(y[i]))
