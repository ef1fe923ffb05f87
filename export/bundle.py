"""checkpoint -> bundle: the one place that decides what a bundle holds and writes its manifest.

Bundle layouts (file names fixed, roles in the manifest):

- ``kind: onnx``   ``policy.onnx`` (role policy; int8 when --int8, else fp32), and with --int8
  ``policy.fp32.onnx`` (role reference: the fp32 graph, for parity and debugging, never loaded).
- ``kind: hybrid`` ``backbone.onnx`` (role backbone: image -> embedding, fp32 or int8),
  ``head.treelite`` (role tree_head: Treelite checkpoint, predicted with treelite.gtil),
  ``head.so`` (role tree_head_lib: TL2cgen-compiled, preferred when it loads on this platform),
  ``head.xgb.json`` (role reference: the XGBoost model it came from) and, with --int8,
  ``backbone.fp32.onnx`` (role reference).

With a signing key, the manifest names its signer and ``manifest.sig`` holds an Ed25519 signature
over the manifest's bytes (see ``edgebc.runtime.signing``); devices load ``head.so`` only from
bundles signed by a key they trust. The bundle is built in a staged folder and only appears at
``out_dir`` once parity passed.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import sys
import tempfile
import warnings
from importlib import metadata
from pathlib import Path

import numpy as np

from edgebc.runtime import signing, versioned
from edgebc.runtime.actions import ACTIONS
from edgebc.runtime.atomic import atomic_write_bytes, atomic_write_json, staged_dir
from edgebc.runtime.errors import BundleError
from edgebc.runtime.manifest import FORMAT, FORMAT_VERSION, MANIFEST, LocalizerSection, artifact_entry, sha256_file
from edgebc.runtime.onnxfile import check_self_contained

from . import onnx_export, quantize, stages, trees
from . import parity as par
from .errors import ExportError

TOOLS = ("torch", "onnx", "onnxruntime", "xgboost", "treelite", "tl2cgen", "numpy", "edgebc")


def tool_versions() -> dict:
    out = {}
    for name in TOOLS:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    out["python"] = sys.version.split()[0]
    return out


def _frames_for(ck, spec, *, calib, calib_size, parity, parity_size, int8) -> tuple:
    calib_set = par.dataset_frames(calib, spec, calib_size, "calibration") if calib is not None else None
    if int8 and calib_set is None:
        calib_set = par.split_frames(ck.path.parent, ck.meta, spec, calib_size)
        if calib_set is None:
            raise ExportError("--int8 needs a calibration set: pass --calib DATASET (a few hundred path images)")
        calib_set.kind = "calibration"
    if parity is not None:
        held = par.dataset_frames(parity, spec, parity_size, "parity")
    else:
        held = (
            par.split_frames(ck.path.parent, ck.meta, spec, parity_size)
            or (
                par.FrameSet(
                    *par.sample(calib_set.images, calib_set.actions, parity_size), calib_set.source, "calibration"
                )
                if calib_set is not None
                else None
            )
            or par.probe_frames(spec, min(parity_size, 256))
        )
    return calib_set, held


def export_bundle(
    ckpt,
    out_dir,
    *,
    int8: bool = False,
    calib=None,
    calib_method: str = "minmax",
    calib_size: int = 300,
    parity=None,
    min_agreement: float = 0.99,
    compile_trees: bool = True,
    opset: int = 17,
    parity_size: int = 1000,
    name: str | None = None,
    sign_key=None,
    stop_hold: dict | None = None,
    on_step=None,
) -> dict:
    """Export the checkpoint ``ckpt`` (run folder or policy.pt) as a bundle folder ``out_dir``; returns the manifest.

    Raises ExportError (and leaves nothing at ``out_dir``) when any parity check agrees on fewer than
    ``min_agreement`` of the held-out frames. ``sign_key``: an Ed25519 private-key file (or key) that
    signs the manifest. ``stop_hold``: the manifest's ``stop_hold`` section (hold_s, creep_speed_mps), checked by
    ``export.options.stop_hold_from_args``. ``on_step(label)`` is called as each stage starts.
    """
    from edgebc.bc.checkpoint import load_checkpoint
    from edgebc.bc.inference import count_params
    from edgebc.bc.model import EmbeddingOutput, ProbsOutput

    step = on_step or (lambda label: None)
    if calib_method not in quantize.CALIB_METHODS:
        raise ExportError(
            f"unknown calibration method {calib_method!r} (choose from {', '.join(quantize.CALIB_METHODS)})"
        )
    if not 0.0 <= min_agreement <= 1.0:
        raise ExportError(f"min_agreement must be within 0..1, got {min_agreement}")
    sign_key = load_signing_key(sign_key)
    step("load checkpoint")
    ck = load_checkpoint(ckpt)
    if ck.head not in ("mlp", "xgboost"):
        raise ExportError(f"{ck.path}: unknown head {ck.head!r} (edge-export knows mlp and xgboost)")
    hybrid = ck.head == "xgboost"
    localizer = _localizer(ck)
    spec = ck.image_spec
    if hybrid and not ck.xgb_path.is_file():
        raise ExportError(f"{ck.path}: the checkpoint has an xgboost head but {ck.xgb_path} is missing")
    step("load frames")
    calib_set, held = _frames_for(
        ck, spec, calib=calib, calib_size=calib_size, parity=parity, parity_size=parity_size, int8=int8
    )

    stem, out_name = ("backbone", "embedding") if hybrid else ("policy", "probs")
    module = EmbeddingOutput(ck.model) if hybrid else ProbsOutput(ck.model)
    precision = "int8" if int8 else "fp32"
    with tempfile.TemporaryDirectory(prefix="edgebc-export-") as work, staged_dir(out_dir) as tmp:
        work = Path(work)
        step("export onnx")
        raw = onnx_export.export_onnx(module, spec.shape, work / "raw.onnx", output_name=out_name, opset=opset)
        fp32_name = f"{stem}.fp32.onnx" if int8 else f"{stem}.onnx"
        onnx_export.optimise_onnx(raw, tmp / fp32_name)
        artifacts = []
        quant = None
        if int8:
            step("quantise int8")
            quant = quantize.quantize_int8(
                raw, tmp / f"{stem}.onnx", calib_set.images, method=calib_method, input_name=onnx_export.INPUT_NAME
            )
        artifacts += graph_artifacts(tmp, stem, fp32_name, int8=int8)
        tree_info = None
        if hybrid:
            step("convert trees")
            tmodel = trees.convert_xgboost(ck.xgb_path, tmp / "head.treelite")
            shutil.copyfile(ck.xgb_path, tmp / "head.xgb.json")
            tree_info = {
                "num_tree": int(tmodel.num_tree),
                "num_feature": int(tmodel.num_feature),
                "engines": ["tl2cgen", "gtil"],
                "compiled": False,
            }
            if tmodel.num_feature != ck.model.embedding_dim:
                raise ExportError(
                    f"{ck.xgb_path}: the XGBoost head reads {tmodel.num_feature} features, "
                    f"the backbone embeds {ck.model.embedding_dim}"
                )
            artifacts.append(
                artifact_entry(
                    tmp, "head.treelite", "tree_head", "treelite", treelite_version=tool_versions()["treelite"]
                )
            )
            if compile_trees and trees.compiler() is not None:
                step("compile trees")
                extra = trees.compile_lib(tmodel, tmp / "head.so")
                artifacts.append(artifact_entry(tmp, "head.so", "tree_head_lib", "tl2cgen", **extra))
                tree_info["compiled"] = True
            else:
                tree_info["not_compiled_because"] = (
                    "--no-compile" if not compile_trees else "no C compiler (gcc) on the exporting host"
                )
                if compile_trees:
                    warnings.warn(
                        "no gcc found: the bundle's tree head will be predicted with treelite.gtil", stacklevel=2
                    )
            artifacts.append(artifact_entry(tmp, "head.xgb.json", "reference", "xgboost-json"))

        manifest = bundle_manifest(
            name=name or Path(out_dir).name,
            kind="hybrid" if hybrid else "onnx",
            precision=precision,
            image_spec=spec.to_dict(),
            size=(spec.height, spec.width),
            preprocessing=ck.model.pre.describe(),
            model={
                "backbone": ck.meta["model"]["backbone"],
                "head": ck.head,
                "config": ck.meta["model"],
                "embedding_dim": int(ck.model.embedding_dim),
                "parameters": count_params(ck.model),
            },
            artifacts=artifacts,
            quantization=quant,
            source=_source(ck),
            tree_head=tree_info,
            embedding_dim=int(ck.model.embedding_dim),
            stop_hold=stop_hold,
        )
        if localizer is not None:
            manifest["localizer"] = localizer
        atomic_write_json(tmp / MANIFEST, manifest)

        step("parity")
        manifest["parity"] = _parity(
            ck, module, tmp, held, hybrid=hybrid, int8=int8, fp32_name=fp32_name, min_agreement=min_agreement
        )
        if manifest["parity"]["passed"]:
            manifest["artifacts"].append(record_parity_frames(tmp, held.images))
        atomic_write_json(tmp / MANIFEST, manifest)
        if not manifest["parity"]["passed"]:
            bad = ", ".join(
                f"{k} {manifest['parity']['checks'][k]['agreement']:.4f}" for k in manifest["parity"]["failed"]
            )
            raise ExportError(
                f"parity failed: argmax agreement below {min_agreement} for {bad} "
                f"on {len(held.images)} frames of {held.source}; nothing was written to {out_dir} "
                "(try another --calib-method or a larger --calib-size, or lower --min-agreement)"
            )
        if sign_key is not None:
            step("sign")
            sign_manifest(tmp, manifest, sign_key)
    return manifest


def bundle_manifest(*, name: str, kind: str, precision: str, image_spec: dict, size: tuple[int, int],
                    preprocessing: dict, model: dict, artifacts: list, quantization, source: dict,
                    tree_head: dict | None = None, embedding_dim: int | None = None,
                    stop_hold: dict | None = None) -> dict:
    """The manifest of every bundle, native or brought in, before its parity section is filled in: what it is,
    what it reads and returns, its artifacts, and where it came from (with a tree head: what the backbone feeds)."""
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": name,
        "kind": kind,
        "precision": precision,
        "classes": list(ACTIONS),
        "image_spec": image_spec,
        **graph_io(*size),
        "preprocessing": preprocessing,
        "model": model,
        "artifacts": artifacts,
        "quantization": quantization,
        "parity": {},
        "tools": tool_versions(),
        "source": source,
    }
    if tree_head is not None:
        manifest["backbone_output"] = {
            "name": "embedding",
            "shape": [None, embedding_dim],
            "meaning": "backbone embedding fed to the tree head",
        }
        manifest["tree_head"] = tree_head
    if stop_hold is not None:
        manifest["stop_hold"] = dict(stop_hold)
    return manifest


def load_signing_key(sign_key):
    """A private-key file (or an already loaded key) for ``--sign``; a bad key fails before any export work."""
    if not isinstance(sign_key, (str, os.PathLike)):
        return sign_key
    try:
        return signing.load_private_key(sign_key)
    except BundleError as e:
        raise ExportError(f"--sign: {e}") from None


def graph_io(height: int, width: int) -> dict:
    """The manifest's ``input`` and ``output`` entries of every bundle graph: raw pixels in, probabilities out."""
    return {
        "input": {
            "name": onnx_export.INPUT_NAME,
            "shape": [None, 1, height, width],
            "dtype": "float32",
            "layout": "NCHW",
            "encoding": "raw grayscale pixel values 0..255 (uint8 image cast to float32)",
        },
        "output": {
            "name": "probs",
            "shape": [None, len(ACTIONS)],
            "meaning": "softmax probabilities in classes order",
        },
    }


def graph_artifacts(bundle: Path, stem: str, fp32_name: str, *, int8: bool) -> list[dict]:
    """Artifact entries of the shipped graph ``{stem}.onnx`` (role ``stem``: policy or backbone) and, for
    an int8 bundle, of the fp32 graph it was quantised from, kept as a reference. A graph that keeps weights in
    an external data file is refused: that file would be outside the manifest's hashes and the signature."""
    for name in {f"{stem}.onnx", fp32_name}:
        try:
            check_self_contained(bundle / name)
        except BundleError as e:
            raise ExportError(f"{e} (edge-export ships single-file graphs: a model over protobuf's 2 GB cannot "
                              "be bundled)") from None
    shipped = artifact_entry(bundle, f"{stem}.onnx", stem, "onnx", precision="int8" if int8 else "fp32",
                             graph=onnx_export.graph_facts(bundle / f"{stem}.onnx"))
    if not int8:
        return [shipped]
    fp32 = artifact_entry(bundle, fp32_name, "reference", "onnx", precision="fp32",
                          graph=onnx_export.graph_facts(bundle / fp32_name))
    return [shipped, fp32]


def sign_manifest(bundle: Path, manifest: dict, key) -> None:
    """Name the signer in the manifest, rewrite it, and sign its exact bytes into ``manifest.sig``."""
    manifest["signer"] = signing.signer_entry(key)
    atomic_write_json(bundle / MANIFEST, manifest)
    atomic_write_bytes(bundle / signing.SIGNATURE, signing.sign((bundle / MANIFEST).read_bytes(), key))


#: Parity frames shipped in the bundle: enough to catch a GPU provider that decides differently, ~10 kB.
PARITY_FRAMES_SHIPPED = 64


def record_parity_frames(bundle: Path, images: np.ndarray, n: int = PARITY_FRAMES_SHIPPED) -> dict:
    """Write ``parity.npz`` (frames + the bundle's CPU outputs on them) into ``bundle``; returns its artifact entry.

    The runtime runs these frames on an accelerator (CUDA, TensorRT) before first use and refuses it
    when it decides differently from the CPU on more than the manifest's agreement threshold allows.
    """
    from edgebc.runtime.policy import load
    from edgebc.runtime.providers import PARITY_FRAMES

    frames = np.ascontiguousarray(par.sample(images, None, n)[0])
    probs = load(bundle).predict_proba(frames)
    np.savez_compressed(bundle / PARITY_FRAMES, images=frames, probs=probs)
    return artifact_entry(bundle, PARITY_FRAMES, "reference", "npz")


def _localizer(ck) -> dict | None:
    """The manifest's ``localizer`` section: the map matcher that drew the training images (the checkpoint's
    record of its data), checked before any work, so a device runs the filter its policy was trained under."""
    rec = ck.meta.get("localizer")
    if rec is None:
        return None
    versioned.validate(rec, LocalizerSection, f"{ck.path}: localizer", error=ExportError,
                       fix="re-train on a dataset from this edgebc's edge-collect")
    return rec


def _source(ck) -> dict:
    keep = {
        k: v
        for k, v in ck.meta.items()
        if k not in ("format", "format_version", "classes", "model", "image_spec", "preprocessing", "localizer")
    }
    src = {"checkpoint": str(ck.path.resolve()), "sha256": sha256_file(ck.path), **keep}
    if ck.xgb_path is not None:
        src["xgboost_head"] = {"path": str(ck.xgb_path.resolve()), "sha256": sha256_file(ck.xgb_path)}
    return src


def _parity(
    ck, module, bundle: Path, held: par.FrameSet, *, hybrid: bool, int8: bool, fp32_name: str, min_agreement: float
) -> dict:
    """Every stage against its reference, and the loaded bundle end to end against torch."""
    from edgebc.bc.inference import outputs as torch_outputs

    x = held.images
    if not hybrid:
        ref = torch_outputs(module, x)
        reference = "torch"
        parts = [stages.graph_stage(fp32_name, int8, "torch")]
    else:
        emb = torch_outputs(module, x)
        ref = trees.predict_xgboost(bundle / "head.xgb.json", emb)
        reference = "torch+xgboost"
        parts = [stages.tree_engines_stage(emb, "xgboost on torch embeddings"),
                 stages.embedding_stage(emb, fp32_name, int8, "torch+xgboost")]
    # The real runtime path, hashes and all; its native library is the one this export just compiled.
    end_to_end = stages.BundleStage(reference, allow_native=True)
    checks = stages.run_stages([*parts, end_to_end], bundle, x, ref)
    out = stages.verdict(checks, held, reference, min_agreement, ref, end_to_end.shipped)
    out["set"]["sha256"] = hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()
    return out
