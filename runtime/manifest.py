"""The bundle manifest, defined once: written by edge-export, validated by runtime.load().

A bundle is a folder holding ``manifest.json`` and the artifacts it lists. The manifest says
what the bundle is (``kind``), what it expects as input, which preprocessing runs where, every
artifact with its role, format and sha256, the parity figures of the export, and the tools that
made it. Nothing about the input is implied.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from .actions import ACTIONS
from .errors import BundleError
from .imagespec import ImageSpec

FORMAT = "edgebc.bundle"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"

#: Roles an artifact can play, and the formats each may have.
ROLES = {
    "policy": {"onnx"},            # image -> probs over ACTIONS
    "backbone": {"onnx"},          # image -> embedding (hybrid bundles)
    "tree_head": {"treelite"},     # embedding -> probs, Treelite checkpoint (portable, gtil fallback)
    "tree_head_lib": {"tl2cgen"},  # embedding -> probs, native library compiled by TL2cgen
    # kept for parity/debugging, not loaded by default; npz: parity frames + the CPU outputs recorded on them
    "reference": {"onnx", "xgboost-json", "npz"},
}
#: Roles a device needs; "reference" artifacts ship for parity and debugging and are never loaded.
RUNTIME_ROLES = ("policy", "backbone", "tree_head", "tree_head_lib")
KINDS = ("onnx", "hybrid")
REQUIRED = ("format", "format_version", "kind", "classes", "image_spec", "input", "preprocessing", "artifacts")


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def artifact_entry(bundle_dir: str | os.PathLike, rel_path: str, role: str, fmt: str, **extra) -> dict:
    """Describe one artifact (file already written inside ``bundle_dir``) for the manifest."""
    p = Path(bundle_dir) / rel_path
    return {"path": rel_path, "role": role, "format": fmt, "sha256": sha256_file(p), "bytes": p.stat().st_size, **extra}


def read_manifest(bundle_dir: str | os.PathLike, *, verify: bool = True) -> dict:
    """Read and validate ``bundle_dir/manifest.json``; with ``verify`` every artifact's size and sha256 is checked."""
    bundle_dir = Path(bundle_dir)
    if not bundle_dir.exists():
        raise BundleError(f"bundle not found: {bundle_dir}")
    if not bundle_dir.is_dir():
        raise BundleError(f"{bundle_dir} is not a bundle folder (expected a folder with {MANIFEST})")
    mpath = bundle_dir / MANIFEST
    if not mpath.exists():
        raise BundleError(f"{bundle_dir} has no {MANIFEST}: not an edgebc bundle (make one with edge-export)")
    try:
        m = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BundleError(f"{mpath} is not valid JSON ({e}); re-export the bundle") from None
    validate_manifest(m, where=str(mpath))
    if verify:
        for a in m["artifacts"]:
            p = bundle_dir / a["path"]
            if not p.is_file():
                raise BundleError(f"{mpath}: artifact {a['path']} ({a['role']}) is missing; re-export the bundle")
            if p.stat().st_size != a["bytes"] or sha256_file(p) != a["sha256"]:
                raise BundleError(
                    f"{p}: sha256 does not match the manifest (tampered or truncated); re-export the bundle"
                )
    return m


def validate_manifest(m: dict, where: str = MANIFEST) -> None:
    if not isinstance(m, dict):
        raise BundleError(f"{where}: manifest must be a JSON object")
    missing = [k for k in REQUIRED if k not in m]
    if missing:
        raise BundleError(f"{where}: missing field(s) {', '.join(missing)}")
    if m["format"] != FORMAT:
        raise BundleError(f"{where}: format is {m['format']!r}, expected {FORMAT!r}")
    if m["format_version"] != FORMAT_VERSION:
        raise BundleError(
            f"{where}: format_version {m['format_version']!r} is not supported "
            f"(this edgebc reads version {FORMAT_VERSION}); re-export with this edgebc"
        )
    if m["kind"] not in KINDS:
        raise BundleError(f"{where}: unknown kind {m['kind']!r} (expected one of {', '.join(KINDS)})")
    if list(m["classes"]) != list(ACTIONS):
        raise BundleError(f"{where}: classes {m['classes']} differ from edgebc's action space {list(ACTIONS)}")
    try:
        ImageSpec.from_dict(m["image_spec"])
    except (TypeError, ValueError) as e:
        raise BundleError(f"{where}: bad image_spec: {e}") from None
    arts = m["artifacts"]
    if not isinstance(arts, list) or not arts:
        raise BundleError(f"{where}: artifacts must be a non-empty list")
    for a in arts:
        for k in ("path", "role", "format", "sha256", "bytes"):
            if k not in a:
                raise BundleError(f"{where}: artifact {a.get('path', '?')} lacks {k!r}")
        if a["role"] not in ROLES or a["format"] not in ROLES[a["role"]]:
            raise BundleError(f"{where}: artifact {a['path']} has unknown role/format {a['role']}/{a['format']}")
        if Path(a["path"]).is_absolute() or ".." in Path(a["path"]).parts:
            raise BundleError(f"{where}: artifact path {a['path']!r} must stay inside the bundle")


def artifacts_by_role(m: dict) -> dict[str, dict]:
    return {a["role"]: a for a in m["artifacts"]}


def runtime_bytes(m: dict) -> int:
    """Bytes of the artifacts a device must hold to run the bundle (every role but ``reference``)."""
    return sum(int(a["bytes"]) for a in m["artifacts"] if a["role"] in RUNTIME_ROLES)
