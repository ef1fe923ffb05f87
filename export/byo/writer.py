"""Write a bring-your-own-model bundle: the wrapped graph (fp32, int8), trees, parity and manifest, atomically."""

from __future__ import annotations

import tempfile
from pathlib import Path

from edgebc.runtime.atomic import atomic_write_json, staged_dir
from edgebc.runtime.manifest import MANIFEST

from .. import onnx_export, quantize, stages
from .. import parity as par
from ..bundle import bundle_manifest, graph_artifacts, load_signing_key, record_parity_frames, sign_manifest
from ..errors import ExportError
from ..options import ExportOptions
from .spec import INPUT, InputSpec


def frames_for(spec: InputSpec, *, calib, calib_size, parity, parity_size, int8):
    ispec = spec.image_spec()
    calib_set = par.dataset_frames(calib, ispec, calib_size, "calibration") if calib is not None else None
    if int8 and calib_set is None:
        raise ExportError("--int8 needs a calibration set: pass --calib DATASET (a few hundred path images)")
    if parity is not None:
        held = par.dataset_frames(parity, ispec, parity_size, "parity")
    elif calib_set is not None:
        held = par.FrameSet(
            *par.sample(calib_set.images, calib_set.actions, parity_size), calib_set.source, "calibration"
        )
    else:
        held = par.probe_frames(ispec, min(parity_size, 256))
    return calib_set, held


def write_bundle(model, out_dir, *, spec, source, reference, model_facts, calib_set, held, options: ExportOptions,
                 kind="onnx", tree=None):
    """Save the wrapped graph (fp32 and, with int8, the QDQ one), run parity, write the manifest; atomically."""
    import onnx

    int8, step = options.int8, options.step
    sign_key = load_signing_key(options.sign_key) if options.sign_key is not None else None  # fails before the work
    stem = "backbone" if kind == "hybrid" else "policy"
    precision = "int8" if int8 else "fp32"
    with tempfile.TemporaryDirectory(prefix="edgebc-byo-") as work, staged_dir(out_dir) as tmp:
        work = Path(work)
        onnx.save(model, work / "wrapped.onnx")
        fp32_name = f"{stem}.fp32.onnx" if int8 else f"{stem}.onnx"
        onnx_export.optimise_onnx(work / "wrapped.onnx", tmp / fp32_name)
        quant = None
        if int8:
            step("quantise int8")
            quant = quantize.quantize_int8(
                work / "wrapped.onnx", tmp / f"{stem}.onnx", calib_set.images, method=options.calib_method,
                input_name=INPUT,
            )
        arts = graph_artifacts(tmp, stem, fp32_name, int8=int8)
        tree_info = None
        if tree is not None:
            step("convert trees")
            tree_info = tree(tmp, arts)
        manifest = bundle_manifest(
            name=options.name or Path(out_dir).name,
            kind=kind,
            precision=precision,
            image_spec=spec.image_spec().to_dict(),
            size=(spec.height, spec.width),
            preprocessing=spec.describe(),
            model=model_facts,
            artifacts=arts,
            quantization=quant,
            source=source,
            tree_head=tree_info,
            embedding_dim=tree_info["num_feature"] if tree_info is not None else None,
            stop_hold=options.stop_hold,
        )
        atomic_write_json(tmp / MANIFEST, manifest)
        step("parity")
        x = held.images
        ref = reference(x)
        vs = source["kind"]
        # The graphs of an onnx bundle are checked one by one; a hybrid's trees have only the reference they were
        # converted from, so the bundle end to end is its check.
        parts = [stages.graph_stage(fp32_name, int8, vs)] if kind == "onnx" else []
        end_to_end = stages.BundleStage(vs)  # the real runtime path, hashes and all
        checks = stages.run_stages([*parts, end_to_end], tmp, x, ref)
        manifest["parity"] = stages.verdict(checks, held, vs, options.min_agreement, ref, end_to_end.shipped)
        failed = manifest["parity"]["failed"]
        if failed:
            bad = ", ".join(f"{k} {checks[k]['agreement']:.4f}" for k in failed)
            raise ExportError(
                f"parity failed: argmax agreement below {options.min_agreement} for {bad} on {len(x)} frames "
                f"of {held.source}; nothing was written to {out_dir}"
            )
        manifest["artifacts"].append(record_parity_frames(tmp, x))
        atomic_write_json(tmp / MANIFEST, manifest)
        if sign_key is not None:
            step("sign")
            sign_manifest(tmp, manifest, sign_key)
    return manifest
