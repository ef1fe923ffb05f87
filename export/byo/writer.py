"""Write a bring-your-own-model bundle: the wrapped graph (fp32, int8), trees, parity and manifest, atomically."""

from __future__ import annotations

import tempfile
from pathlib import Path

from edgebc.runtime.actions import ACTIONS
from edgebc.runtime.atomic import atomic_write_json, staged_dir
from edgebc.runtime.manifest import FORMAT, FORMAT_VERSION, MANIFEST

from .. import onnx_export, quantize
from .. import parity as par
from ..bundle import graph_artifacts, graph_io, load_signing_key, record_parity_frames, sign_manifest, tool_versions
from ..errors import ExportError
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


def write_bundle(
    model,
    out_dir,
    *,
    spec,
    source,
    reference,
    model_facts,
    int8,
    calib_set,
    held,
    calib_method,
    min_agreement,
    name,
    step,
    kind="onnx",
    tree=None,
    sign_key=None,
):
    """Save the wrapped graph (fp32 and, with int8, the QDQ one), run parity, write the manifest; atomically."""
    import onnx

    from edgebc.runtime.policy import load

    sign_key = load_signing_key(sign_key) if sign_key is not None else None  # a bad key fails before the work
    stem, out_name = ("backbone", "embedding") if kind == "hybrid" else ("policy", "probs")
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
                work / "wrapped.onnx", tmp / f"{stem}.onnx", calib_set.images, method=calib_method, input_name=INPUT
            )
        arts = graph_artifacts(tmp, stem, fp32_name, int8=int8)
        tree_info = None
        if tree is not None:
            step("convert trees")
            tree_info = tree(tmp, arts)
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": name or Path(out_dir).name,
            "kind": kind,
            "precision": precision,
            "classes": list(ACTIONS),
            "image_spec": spec.image_spec().to_dict(),
            **graph_io(spec.height, spec.width),
            "preprocessing": spec.describe(),
            "model": model_facts,
            "artifacts": arts,
            "quantization": quant,
            "parity": {},
            "tools": tool_versions(),
            "source": source,
        }
        if tree_info is not None:
            manifest["backbone_output"] = {
                "name": out_name,
                "shape": [None, tree_info["num_feature"]],
                "meaning": "backbone embedding fed to the tree head",
            }
            manifest["tree_head"] = tree_info
        atomic_write_json(tmp / MANIFEST, manifest)
        step("parity")
        x = held.images
        ref = reference(x)
        checks = {}
        if kind == "onnx":
            checks["onnx_fp32"] = par.compare(ref, onnx_export.run_onnx(tmp / fp32_name, x), source["kind"])
            if int8:
                checks["onnx_int8"] = par.compare(ref, onnx_export.run_onnx(tmp / "policy.onnx", x), source["kind"])
        policy = load(tmp)  # the real runtime path, hashes and all
        shipped = policy.predict_proba(x)
        checks["bundle"] = par.compare(ref, shipped, source["kind"]) | {
            "engine": getattr(policy.backend, "engine", "onnxruntime")
        }
        failed = [k for k, c in checks.items() if c["agreement"] < min_agreement]
        manifest["parity"] = {
            "set": held.describe(),
            "reference": source["kind"],
            "min_agreement": min_agreement,
            "checks": checks,
            "passed": not failed,
            "failed": failed,
        }
        if held.actions is not None:
            manifest["parity"]["accuracy"] = {
                source["kind"]: par.accuracy(ref, held.actions),
                "bundle": par.accuracy(shipped, held.actions),
            }
        if failed:
            bad = ", ".join(f"{k} {checks[k]['agreement']:.4f}" for k in failed)
            raise ExportError(
                f"parity failed: argmax agreement below {min_agreement} for {bad} on {len(x)} frames "
                f"of {held.source}; nothing was written to {out_dir}"
            )
        manifest["artifacts"].append(record_parity_frames(tmp, x))
        atomic_write_json(tmp / MANIFEST, manifest)
        if sign_key is not None:
            step("sign")
            sign_manifest(tmp, manifest, sign_key)
    return manifest
