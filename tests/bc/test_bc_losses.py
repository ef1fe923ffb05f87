"""The loss options: focal loss reduces to cross-entropy at gamma 0 and down-weights easy frames above it."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from edgebc.bc.train import LOSSES, TrainConfig, TrainError


def test_focal_is_cross_entropy_at_gamma_zero_and_smaller_above():
    torch.manual_seed(0)
    logits, y = torch.randn(32, 4), torch.randint(0, 4, (32,))
    ce = F.cross_entropy(logits, y)
    assert torch.allclose(LOSSES["focal"](logits, y, None, TrainConfig(focal_gamma=0.0)), ce)
    assert LOSSES["focal"](logits, y, None, TrainConfig(focal_gamma=2.0)) < ce
    w = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert torch.allclose(LOSSES["ce"](logits, y, w, TrainConfig()), F.cross_entropy(logits, y, weight=w))


@pytest.mark.parametrize(
    "bad", [dict(loss="hinge"), dict(head="svm"), dict(split="kfold"), dict(epochs=0), dict(class_weights="auto")]
)
def test_bad_options_are_train_errors(bad):
    with pytest.raises(TrainError):
        TrainConfig(**bad).validate()
