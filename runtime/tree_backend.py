"""The ``hybrid`` bundle kind: ONNX backbone (image -> embedding) + tree head (embedding -> probs).

The tree head runs the TL2cgen-compiled library (through its C ABI, ``treelib``) when the bundle has
one built for this OS and CPU and it loads; otherwise the portable Treelite checkpoint through
``treelite.gtil``, which needs the ``trees`` extra. Which engine
runs, and why, is on ``backend.engine`` / ``backend.engine_reason``. ``threads`` caps onnxruntime's
intra-op pool and gtil's threads for batches; a single frame's trees run on one thread.
"""
from __future__ import annotations

import platform
from pathlib import Path

import numpy as np

from .errors import BundleError, MissingExtra
from .extras import available
from .manifest import artifacts_by_role
from .onnx_backend import open_session
from .policy import register_backend
from .treelib import CompiledTrees


class HybridBackend:
    def __init__(self, bundle_dir: Path, manifest: dict, threads: int | None, execution=None):
        arts = artifacts_by_role(manifest)
        for role in ("backbone", "tree_head"):
            if role not in arts:
                raise BundleError(f"{bundle_dir}: a 'hybrid' bundle needs an artifact with role {role!r}")
        # The backbone runs on the requested execution providers; the tree head always on the CPU.
        int8 = manifest.get("precision") == "int8"
        self.session, self.execution = open_session(
            bundle_dir / arts["backbone"]["path"], threads, execution, int8=int8
        )
        self.input_name = self.session.get_inputs()[0].name
        self.embedding_name = self.session.get_outputs()[0].name
        self.nthread = int(threads) if threads else -1  # -1: the libraries' default, all cores
        self.predictor = self.model = None
        lib = arts.get("tree_head_lib")
        self.engine_reason = "the bundle has no compiled tree library"
        if lib is not None:
            self.engine_reason = self._try_lib(bundle_dir / lib["path"], lib)
        if self.predictor is not None:
            self.engine = "tl2cgen"
        else:
            if not available("treelite"):
                raise MissingExtra(
                    f"{bundle_dir}: the tree head cannot run here ({self.engine_reason}) and treelite is not "
                    "installed for the portable fallback: pip install 'edgebc[trees]'"
                )
            import treelite.gtil

            self.engine, self._gtil = "gtil", treelite.gtil
            self.model = _load_treelite(bundle_dir / arts["tree_head"]["path"])

    def _try_lib(self, path: Path, art: dict) -> str:
        here = {"system": platform.system().lower(), "machine": platform.machine().lower()}
        built = {k: art.get(k) for k in here}
        if built != here:
            return (
                f"head library built for {built['system']}/{built['machine']}, "
                f"this is {here['system']}/{here['machine']}"
            )
        try:
            # Called through its C ABI, one row per call on this thread: no Python tree package, and no
            # OpenMP team (TL2cgen's batch predictor spun one beside onnxruntime's threads, tripling
            # act()'s p99 at 2 threads on 2 cores).
            self.predictor = CompiledTrees(path)
        except Exception as e:  # a library that does not load here (libc, corrupt) falls back, it does not crash
            return f"cannot load {path.name} ({type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''})"
        return f"compiled library {path.name} (ctypes)"

    def embed(self, x: np.ndarray) -> np.ndarray:
        return self.session.run([self.embedding_name], {self.input_name: x})[0]

    def predict_head(self, emb: np.ndarray) -> np.ndarray:
        """N x D float32 embeddings -> N x 4 probabilities with the chosen tree engine."""
        if self.predictor is not None:
            p = self.predictor.predict(emb)
        else:
            p = self._gtil.predict(self.model, emb, nthread=1 if len(emb) == 1 else self.nthread)
        return p.reshape(len(emb), -1)

    def predict_proba(self, x: np.ndarray) -> np.ndarray:
        return self.predict_head(self.embed(x))


def _load_treelite(path: Path):
    import treelite

    try:
        return treelite.Model.deserialize(str(path))
    except Exception as e:  # treelite raises TreeliteError or a bare RuntimeError on bad bytes
        raise BundleError(
            f"{path}: Treelite cannot read this tree head ({type(e).__name__}); re-export the bundle"
        ) from None


register_backend("hybrid")(HybridBackend)
