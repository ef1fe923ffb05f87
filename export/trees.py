"""The XGBoost head -> Treelite checkpoint (portable, predicts with treelite.gtil) -> TL2cgen native library."""
from __future__ import annotations

import contextlib
import io
import shutil
from pathlib import Path

import numpy as np

from edgebc.runtime.manifest import host_platform

from .errors import ExportError


def convert_xgboost(xgb_json: Path, dst: Path):
    """Load ``head.xgb.json`` with Treelite's XGBoost frontend and save it as a Treelite checkpoint at ``dst``."""
    import treelite

    if not Path(xgb_json).is_file():
        raise ExportError(
            f"the checkpoint has an xgboost head but {xgb_json} is missing; re-train or copy it beside policy.pt"
        )
    try:
        model = treelite.frontend.load_xgboost_model(str(xgb_json))
    except treelite.TreeliteError as e:
        raise ExportError(
            f"{xgb_json}: Treelite cannot read this XGBoost model ({str(e).splitlines()[0][:200]})"
        ) from None
    model.serialize(str(dst))
    return model


def compiler() -> str | None:
    """The C compiler TL2cgen will use, or None when there is none (the bundle then ships gtil only)."""
    return shutil.which("gcc")


def compile_lib(model, dst: Path, *, threads: int | None = None) -> dict:
    """Compile ``model`` to a native shared library with TL2cgen and gcc; returns manifest extras."""
    import tl2cgen

    if compiler() is None:
        raise ExportError("no C compiler (gcc) found to compile the tree head; pass --no-compile to ship gtil only")
    # parallel_comp splits big ensembles over translation units so gcc does not choke on one huge file.
    params = {"parallel_comp": max(1, min(8, model.num_tree // 50))} if model.num_tree > 100 else {}
    # TL2cgen's native log callback print()s to stdout; keep stdout clean for `edge-export --json`.
    with contextlib.redirect_stdout(io.StringIO()):
        tl2cgen.export_lib(model, toolchain="gcc", libpath=str(dst), params=params, nthread=threads)
    return {"toolchain": "gcc", **host_platform()}


def predict_gtil(model, emb: np.ndarray, nthread: int = -1) -> np.ndarray:
    import treelite

    return treelite.gtil.predict(model, np.ascontiguousarray(emb, dtype=np.float32), nthread=nthread).reshape(
        len(emb), -1
    )


def predict_lib(lib: Path, emb: np.ndarray) -> np.ndarray:
    import tl2cgen

    pred = tl2cgen.Predictor(str(lib))
    return pred.predict(tl2cgen.DMatrix(np.ascontiguousarray(emb, dtype=np.float32))).reshape(len(emb), -1)


def predict_xgboost(xgb_json: Path, emb: np.ndarray) -> np.ndarray:
    """The reference: XGBoost itself on the same embeddings."""
    import xgboost as xgb

    booster = xgb.Booster(model_file=str(xgb_json))
    return booster.predict(xgb.DMatrix(emb)).reshape(len(emb), -1)
