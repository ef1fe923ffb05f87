"""The ``hybrid`` bundle kind: ONNX backbone (image -> embedding) + tree head (embedding -> probs).

The tree head runs the TL2cgen-compiled library when the bundle has one built for this OS and CPU,
the bundle's trust allows native code (signed by a trusted key, or ``allow_native``) and it loads;
otherwise the portable Treelite checkpoint through ``treelite.gtil``. Which engine runs, and why, is
on ``backend.engine`` / ``backend.engine_reason``. ``threads`` caps onnxruntime's
intra-op pool and the tree engine's threads for batches; a single frame's trees run on one thread.
"""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from .errors import BundleError
from .manifest import Artifact, Bundle, host_platform, sha256_file
from .onnx_backend import check_graph, make_session
from .policy import register_backend
from .signing import Trust


class HybridBackend:
    def __init__(self, bundle: Bundle, threads: int | None, trust: Trust):
        m = bundle.manifest
        path = bundle.path("backbone")
        self.session = make_session(path, threads)
        out = m.backbone_output.name if m.backbone_output is not None else None
        self.input_name, self.embedding_name = check_graph(self.session, path, m.image_spec.to_spec(), out)
        self.nthread = int(threads) if threads else -1  # -1: the libraries' default, all cores
        self.predictor = self.predictor1 = self.model = None
        lib = m.artifact("tree_head_lib")
        self.engine_reason = "the bundle has no compiled tree library"
        if lib is not None and not trust.native_ok:
            # dlopen runs the library's constructors: no check after it could undo what they did.
            self.engine_reason = f"compiled library {lib.path} not loaded: {trust.reason}"
        elif lib is not None:
            self.engine_reason = self._try_lib(bundle.path("tree_head_lib"), lib, trust.reason)
        if self.predictor is not None:
            import tl2cgen

            self.engine, self._tl2cgen = "tl2cgen", tl2cgen
        else:
            import treelite.gtil

            self.engine, self._gtil = "gtil", treelite.gtil
            self.model = _load_treelite(bundle.path("tree_head"))

    def _try_lib(self, path: Path, art: Artifact, why: str) -> str:
        here = host_platform()
        built = {k: getattr(art, k) for k in here}
        if built != here:
            return (
                f"head library built for {built['system']}/{built['machine']}, "
                f"this is {here['system']}/{here['machine']}"
            )
        # dlopen a private copy whose hash is checked after copying: the file the signature vouches for
        # is the file that runs, even if someone rewrites the bundle between the check and the load.
        with tempfile.TemporaryDirectory(prefix="edgebc-lib-") as tmp:
            private = Path(tmp) / path.name
            shutil.copyfile(path, private)
            if sha256_file(private) != art.sha256:
                raise BundleError(f"{path} changed while the bundle was loading; load it again")
            try:
                import tl2cgen

                batch = tl2cgen.Predictor(str(private), nthread=self.nthread if self.nthread > 0 else None)
                # TL2cgen parallelises over rows: one frame gains nothing from a pool, and an OpenMP team
                # spinning beside onnxruntime's threads tripled act()'s p99 at 2 threads on 2 cores.
                single = batch if self.nthread == 1 else tl2cgen.Predictor(str(private), nthread=1)
            except Exception as e:  # a library that does not load here (libc, corrupt) falls back, not crashes
                why_not = f"{type(e).__name__}: {str(e).splitlines()[0][:120]}" if str(e) else type(e).__name__
                return f"cannot load {path.name} ({why_not})"
        self.predictor, self.predictor1 = batch, single
        return f"compiled library {path.name} ({why})"

    def embed(self, x: np.ndarray) -> np.ndarray:
        return self.session.run([self.embedding_name], {self.input_name: x})[0]

    def predict_head(self, emb: np.ndarray) -> np.ndarray:
        """N x D float32 embeddings -> N x 4 probabilities with the chosen tree engine."""
        one = len(emb) == 1
        if self.predictor is not None:
            # A DMatrix copies its input, so it cannot be preallocated and refilled; it costs a few us.
            p = (self.predictor1 if one else self.predictor).predict(self._tl2cgen.DMatrix(emb))
        else:
            p = self._gtil.predict(self.model, emb, nthread=1 if one else self.nthread)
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
