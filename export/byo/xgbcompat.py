"""XGBoost JSON models that Treelite 4.1.2 cannot parse as saved (xgboost >= 3.1), made readable where lossless."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import ExportError


def xgboost_json_for_treelite(path: Path, dst: Path) -> Path:
    """A copy of an XGBoost JSON model that Treelite 4.1.2 parses: xgboost >= 3.1 adds a ``cats`` block (the
    categorical re-coder) and may write ``base_score`` as a vector; without categorical features neither
    changes the model, so the empty ``cats`` is dropped and an all-equal vector becomes its scalar.
    Anything else is refused with the way out in the message."""
    try:
        doc = json.loads(Path(path).read_text())
        learner = doc["learner"]
        model = learner["gradient_booster"]["model"]
    except (OSError, ValueError, KeyError, TypeError):
        raise ExportError(
            f"{path}: not an XGBoost JSON model (save it with booster.save_model('model.json'))"
        ) from None
    version = tuple(doc.get("version", [0]))
    cats = model.pop("cats", None)
    if cats and any(cats.get(k) for k in ("enc", "feature_segments", "sorted_idx")):
        raise ExportError(
            f"{path}: saved by xgboost {'.'.join(map(str, version))} with categorical features, which Treelite "
            "4.1.2 cannot read; retrain without enable_categorical, or with xgboost==2.1.4"
        )
    lmp = learner.get("learner_model_param", {})
    bs = str(lmp.get("base_score", ""))
    if bs.startswith("["):
        vals = {float(v) for v in bs.strip("[]").split(",") if v.strip()}
        if len(vals) != 1:
            raise ExportError(
                f"{path}: saved by xgboost {'.'.join(map(str, version))} with one base_score per class, which "
                "Treelite 4.1.2 cannot represent; retrain with xgboost==2.1.4 (pip install xgboost==2.1.4)"
            )
        lmp["base_score"] = f"{vals.pop():E}"
    Path(dst).write_text(json.dumps(doc))
    return Path(dst)
