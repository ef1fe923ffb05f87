"""The reported metrics agree with a hand computation on a known set of predictions."""
from __future__ import annotations

import pytest

from edgebc.bc.metrics import classification_metrics


def test_metrics_match_hand_computation():
    # forward: 3 true, 2 predicted right; left: 2 true, both right; right: 1 true, predicted left; stop: none.
    y_true = [0, 0, 0, 1, 1, 2]
    y_pred = [0, 0, 1, 1, 1, 1]
    m = classification_metrics(y_true, y_pred)
    assert m["n"] == 6
    assert m["accuracy"] == pytest.approx(4 / 6)
    assert m["confusion"] == [[2, 1, 0, 0], [0, 2, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]]
    # Per class: forward P=2/2 R=2/3; left P=2/4 R=2/2; right P=0 R=0; stop has no support.
    f_fwd = 2 * 1 * (2 / 3) / (1 + 2 / 3)
    f_left = 2 * 0.5 * 1 / 1.5
    assert m["per_class"]["forward"]["f1"] == pytest.approx(f_fwd)
    assert m["per_class"]["left"]["precision"] == pytest.approx(0.5)
    assert m["per_class"]["stop"]["support"] == 0
    # Weighted by support 3/2/1/0 over 6 frames; macro over all four actions (stop counts as 0).
    assert m["weighted"]["f1"] == pytest.approx((3 * f_fwd + 2 * f_left + 0) / 6)
    assert m["weighted"]["recall"] == pytest.approx(4 / 6)
    assert m["macro"]["precision"] == pytest.approx((1 + 0.5 + 0 + 0) / 4)
    assert m["macro"]["f1"] == pytest.approx((f_fwd + f_left) / 4)
