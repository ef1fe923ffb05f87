"""The bundle manifest, defined once: written by edge-export, validated by runtime.load().

A bundle is a folder holding ``manifest.json`` and the artifacts it lists. The manifest says
what the bundle is (``kind``), what it expects as input, which preprocessing runs where, every
artifact with its role, format and sha256, the parity figures of the export, the tools that
made it and, when signed, who signed it (``signer``; the signature is ``manifest.sig`` beside it).
Nothing about the input is implied. ``Manifest`` is the one schema; ``read_bundle`` the one reader.
"""
from __future__ import annotations

import hashlib
import os
import platform
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from msgspec import Meta, Struct

from . import versioned
from .actions import ACTIONS
from .errors import BundleError
from .imagespec import ImageSpecSchema
from .localization import MAP_MATCHED_METHODS, LocalizationError, MapMatchConfig
from .safety_config import SafetyFilterConfig
from .stop_hold_config import StopHoldConfig

FORMAT = "edgebc.bundle"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
FIX = "re-export the bundle with edge-export"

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
#: The roles each bundle kind must have.
KIND_ROLES = {"onnx": ("policy",), "hybrid": ("backbone", "tree_head")}
KINDS = tuple(KIND_ROLES)

# The schema's enumerations, derived from the tables above so each fact has one home.
Role = Literal[tuple(ROLES)]
ArtifactFormat = Literal[tuple(sorted(set().union(*ROLES.values())))]
Kind = Literal[KINDS]

Hex64 = Annotated[str, Meta(pattern="^[0-9a-f]{64}$")]
Name = Annotated[str, Meta(min_length=1, max_length=256)]


class Artifact(Struct, forbid_unknown_fields=True, frozen=True):
    path: Name
    role: Role
    format: ArtifactFormat
    sha256: Hex64
    bytes: Annotated[int, Meta(ge=0)]
    precision: Literal["fp32", "int8"] | None = None
    graph: dict[str, Any] | None = None
    treelite_version: str | None = None
    toolchain: str | None = None  # a compiled library: what built it, and the platform it runs on
    system: str | None = None
    machine: str | None = None


class InputSpec(Struct, forbid_unknown_fields=True):
    name: Name
    shape: list[Annotated[int, Meta(ge=1)] | None]
    dtype: Literal["float32"] = "float32"
    layout: Literal["NCHW"] = "NCHW"
    encoding: str | None = None


class OutputSpec(Struct, forbid_unknown_fields=True):
    name: Name
    shape: list[Annotated[int, Meta(ge=1)] | None] | None = None
    meaning: str | None = None


class Signer(Struct, forbid_unknown_fields=True):
    algorithm: Literal["ed25519"]
    public_key: Hex64  # the raw 32-byte Ed25519 public key, hex
    fingerprint: Hex64  # sha256 of the raw public key


class LocalizerSection(Struct, forbid_unknown_fields=True, frozen=True):
    """How a device localizes for this policy: the map matcher of ``edgebc.runtime.localization`` with the
    settings the training images were drawn under (edge-export copies them from the training data's record).
    ``noise`` names the sensor model they were set for (edge-collect's ``--noise``)."""

    method: Literal[MAP_MATCHED_METHODS]
    config: dict[str, Any]  # MapMatchConfig fields, checked (and named in an error) by MapMatchConfig.from_dict
    noise: str | None = None

    def __post_init__(self):
        try:  # raised during msgspec.convert, a ValueError becomes a ValidationError naming the section
            MapMatchConfig.from_dict(self.config, "config")
        except LocalizationError as e:
            raise ValueError(str(e)) from None

    def map_match_config(self) -> MapMatchConfig:
        return MapMatchConfig.from_dict(self.config)


class Manifest(Struct, forbid_unknown_fields=True):
    format: str  # FORMAT and FORMAT_VERSION, checked before the schema (versioned.check_format)
    format_version: int
    kind: Kind
    classes: list[str]
    image_spec: ImageSpecSchema
    input: InputSpec
    output: OutputSpec
    preprocessing: dict[str, Any]
    artifacts: Annotated[list[Artifact], Meta(min_length=1)]
    name: versioned.FileName | None = None
    precision: Literal["fp32", "int8"] = "fp32"
    model: dict[str, Any] | None = None
    backbone_output: OutputSpec | None = None
    tree_head: dict[str, Any] | None = None
    quantization: dict[str, Any] | None = None
    parity: dict[str, Any] = {}
    tools: dict[str, Any] = {}
    source: dict[str, Any] = {}
    signer: Signer | None = None
    #: How a device should run the bundle behind runtime.safety.SafetyFilter (optional; absent in older bundles).
    safety_filter: SafetyFilterConfig | None = None
    #: How a device should localize for the bundle (optional; absent where the training data was not drawn
    #: under map matching, and in older bundles).
    localizer: LocalizerSection | None = None
    #: How a device should hold the policy's stops beside it (optional; absent: the policy's stops as it says them).
    stop_hold: StopHoldConfig | None = None

    def artifact(self, role: str) -> Artifact | None:
        return next((a for a in self.artifacts if a.role == role), None)


def host_platform() -> dict:
    """What a compiled library is tied to: the runtime loads it only on the same OS and CPU architecture."""
    return {"system": platform.system().lower(), "machine": platform.machine().lower()}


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


@dataclass(frozen=True)
class Bundle:
    """A bundle folder whose manifest validated, whose signature (if any) verified and, with ``verify``,
    whose every artifact is a regular file inside the folder with the size and sha256 the manifest says."""

    dir: Path  # resolved
    manifest: Manifest
    raw: dict  # the manifest as read, for reports and /model
    data: bytes = field(repr=False)  # the exact bytes of manifest.json: what a signature covers
    signature: bytes | None = field(default=None, repr=False)

    def path(self, role: str) -> Path | None:
        """The checked file of the (runtime) artifact with ``role``, or None when the bundle has none."""
        a = self.manifest.artifact(role)
        return None if a is None else self.dir / a.path


def read_bundle(bundle_dir: str | os.PathLike, *, verify: bool = True) -> Bundle:
    """Read, validate and (with ``verify``) hash-check a bundle; every problem is a one-line BundleError."""
    given = Path(bundle_dir)
    if not given.exists():
        raise BundleError(f"bundle not found: {given}")
    if not given.is_dir():
        raise BundleError(f"{given} is not a bundle folder (expected a folder with {MANIFEST})")
    root = given.resolve()
    mpath = given / MANIFEST
    if not os.path.lexists(root / MANIFEST):
        raise BundleError(f"{given} has no {MANIFEST}: not an edgebc bundle (make one with edge-export)")
    _check_own_file(root, MANIFEST, str(given), what=MANIFEST)
    data = versioned.read_bytes(root / MANIFEST, error=BundleError, fix=FIX)
    raw = versioned.parse_object(data, mpath, error=BundleError, fix=FIX)
    manifest = validate_manifest(raw, where=str(mpath))
    from . import signing

    sig_path = root / signing.SIGNATURE
    signature = None
    if os.path.lexists(sig_path):
        _check_own_file(root, signing.SIGNATURE, str(mpath), what="signature")
        signature = versioned.read_bytes(sig_path, error=BundleError, fix=FIX, limit=4096)
    signing.verify(data, signature, manifest.signer, str(mpath))
    for a in manifest.artifacts:  # all paths checked before any file is opened or hashed
        _check_own_file(root, a.path, str(mpath), what=f"artifact {a.path} ({a.role})")
    if verify:
        for a in manifest.artifacts:
            p = root / a.path
            if p.stat().st_size != a.bytes or _sha256_regular(p) != a.sha256:
                raise BundleError(
                    f"{given / a.path}: sha256 does not match the manifest (tampered or truncated); {FIX}"
                )
    return Bundle(dir=root, manifest=manifest, raw=raw, data=data, signature=signature)


def _check_own_file(root: Path, rel: str, where: str, *, what: str) -> None:
    """``root/rel`` must be a regular file of the bundle itself: no symlink anywhere on its way, not outside
    ``root`` once resolved, not a folder, FIFO or device. Checked with lstat, so nothing is opened."""
    p = root / rel
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        raise BundleError(f"{where}: {what} is missing; {FIX}") from None
    except OSError as e:  # a path through a regular file, a name too long
        raise BundleError(f"{where}: {what} cannot be read ({e.strerror}); {FIX}") from None
    resolved = p.resolve()
    if not resolved.is_relative_to(root):
        raise BundleError(f"{where}: {what} resolves to {resolved}, outside the bundle folder; refused")
    if stat.S_ISLNK(st.st_mode) or resolved != Path(os.path.normpath(p)):
        raise BundleError(f"{where}: {what} is a symlink (or lies under one); a bundle ships its own files. {FIX}")
    if not stat.S_ISREG(st.st_mode):
        kind = "folder" if stat.S_ISDIR(st.st_mode) else "FIFO" if stat.S_ISFIFO(st.st_mode) else "special file"
        raise BundleError(f"{where}: {what} is a {kind}, not a regular file; {FIX}")


def _sha256_regular(p: Path) -> str:
    # O_NOFOLLOW|O_NONBLOCK: a file swapped for a symlink or FIFO since the lstat is refused, not followed or waited on.
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError as e:
        raise BundleError(f"{p} cannot be read ({e.strerror}); {FIX}") from None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            raise BundleError(f"{p} is not a regular file; {FIX}")
        h = hashlib.sha256()
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()


def read_manifest(bundle_dir: str | os.PathLike, *, verify: bool = True) -> dict:
    """The validated manifest of ``bundle_dir`` as a dict; ``verify`` also checks every artifact's size and sha256."""
    return read_bundle(bundle_dir, verify=verify).raw


def validate_manifest(m: Any, where: str = MANIFEST) -> Manifest:
    """``m`` checked against the Manifest schema and the rules between its fields; one-line BundleError otherwise."""
    if not isinstance(m, dict):
        raise BundleError(f"{where}: manifest must be a JSON object; {FIX}")
    versioned.check_format(m, where, format=FORMAT, versions=FORMAT_VERSION, error=BundleError, fix=FIX)
    man = versioned.validate(m, Manifest, where, error=BundleError, fix=FIX)
    if man.classes != list(ACTIONS):
        raise BundleError(f"{where}: classes {man.classes} differ from edgebc's action space {list(ACTIONS)}")
    roles: set[str] = set()
    paths: set[str] = set()
    for a in man.artifacts:
        if a.format not in ROLES[a.role]:
            raise BundleError(f"{where}: artifact {a.path} has unknown role/format {a.role}/{a.format}")
        parts = Path(a.path).parts
        if Path(a.path).is_absolute() or ".." in parts or "\x00" in a.path:
            raise BundleError(f"{where}: artifact path {a.path!r} must stay inside the bundle")
        if a.role != "reference" and a.role in roles:
            raise BundleError(f"{where}: two artifacts have role {a.role!r}; a bundle has one of each. {FIX}")
        norm = os.path.normpath(a.path)
        if norm in paths or norm == MANIFEST:
            raise BundleError(f"{where}: artifact path {a.path!r} is listed twice (or names the manifest). {FIX}")
        roles.add(a.role)
        paths.add(norm)
    missing = [r for r in KIND_ROLES[man.kind] if r not in roles]
    if missing:
        raise BundleError(f"{where}: a {man.kind!r} bundle needs an artifact with role {missing[0]!r}; {FIX}")
    shape = man.input.shape
    want = [1, man.image_spec.height, man.image_spec.width]
    if len(shape) != 4 or any(s is not None and s != w for s, w in zip(shape[1:], want)):
        raise BundleError(
            f"{where}: input.shape {shape} disagrees with image_spec {want[1]}x{want[2]} "
            f"(expected [N, 1, {want[1]}, {want[2]}]); {FIX}"
        )
    return man


def artifacts_by_role(m: dict) -> dict[str, dict]:
    """Role -> artifact entry of a validated manifest dict (which has one artifact per runtime role)."""
    return {a["role"]: a for a in m["artifacts"]}


def runtime_bytes(m: dict) -> int:
    """Bytes of the artifacts a device must hold to run the bundle (every role but ``reference``)."""
    return sum(int(a["bytes"]) for a in m["artifacts"] if a["role"] in RUNTIME_ROLES)
