"""bench.dagger_states: the figures of a DAgger round's data, counted as documented."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from bench.dagger_states import figures


def test_standing_labels_flips_and_the_student_s_disagreements_are_counted():
    # one episode: moving forward twice, then standing four frames whose labels go stop, stop, forward, stop
    actions = np.array([0, 0, 3, 3, 0, 3])
    ctx = {"speed": [2.0, 1.0, 0.0, 0.05, 0.0, 0.0], "episode": [7] * 6,
           "driver": ["expert", "policy", "policy", "policy", "policy", "expert"],
           "policy_action": ["forward", "forward", "stop", "stop", "stop", "stop"]}
    f = figures(SimpleNamespace(actions=actions, context=ctx))
    assert f["frames"] == 6 and f["stop_share"] == pytest.approx(3 / 6)
    assert f["standing_share"] == pytest.approx(4 / 6) and f["stop_share_standing"] == pytest.approx(3 / 4)
    assert f["label_flips_standing"] == pytest.approx(2 / 3)  # stop-stop, stop-forward, forward-stop
    assert f["student_share"] == pytest.approx(4 / 6)
    # on its own steps it differed once (it stopped where the teacher went), standing likewise once in four
    assert f["disagreement_own_steps"] == pytest.approx(1 / 4) and f["disagreement_standing"] == pytest.approx(1 / 4)
    assert f["student_stops_teacher_goes_standing"] == 1.0
    # the expert's own data has no student columns: nothing said about a student
    plain = figures(SimpleNamespace(actions=actions, context={k: ctx[k] for k in ("speed", "episode")}))
    assert "student_share" not in plain
