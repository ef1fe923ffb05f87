"""Bundle signatures: who made a bundle, and whether this device runs its native code.

``edge-export --sign KEY`` records the signer (algorithm, raw public key, its fingerprint) in
``manifest.json``, then writes an Ed25519 signature over the exact bytes of that file to
``manifest.sig`` beside it. Every artifact's sha256 is in the manifest, so the signature covers
them all. A signature is always checked against the key the manifest names: a signature that does
not verify is a tampered bundle and is refused. Whether the signer is *trusted* is the device's
call: its public-key files come from ``trusted_keys`` or ``$EDGEBC_TRUSTED_KEYS``. Only a bundle
signed by a trusted key (or loaded with ``allow_native``) may have its compiled library dlopen'ed,
since loading a shared library runs its constructors before any check could refuse it.

Keys are PEM files: PKCS#8 for the private key (mode 0600), SubjectPublicKeyInfo for the public one.
The fingerprint is the hex sha256 of the raw 32-byte public key.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Union

from .errors import BundleError

if TYPE_CHECKING:  # cryptography is imported when a signature or key is actually handled
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

ALGORITHM = "ed25519"
SIGNATURE = "manifest.sig"
TRUSTED_KEYS_ENV = "EDGEBC_TRUSTED_KEYS"
PRIVATE_KEY = "edgebc-signing.key"
PUBLIC_KEY = "edgebc-signing.pub"

KeySource = Union[str, os.PathLike, "Ed25519PublicKey"]


class KeyFileError(BundleError):
    """A signing or trusted key file is missing or not an Ed25519 key."""


def _raw(public_key: "Ed25519PublicKey") -> bytes:
    from cryptography.hazmat.primitives import serialization

    return public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def fingerprint(public_key: "Ed25519PublicKey") -> str:
    """Hex sha256 of the raw 32-byte public key: the name a signer goes by in manifests and reports."""
    return hashlib.sha256(_raw(public_key)).hexdigest()


def load_private_key(path: str | os.PathLike) -> "Ed25519PrivateKey":
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    data = _read_key(path)
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as e:
        raise KeyFileError(
            f"{path} is not an unencrypted PEM private key ({str(e).splitlines()[0][:120]}); "
            "make one with edge-export keygen"
        ) from None
    if not isinstance(key, Ed25519PrivateKey):
        raise KeyFileError(f"{path} is a {type(key).__name__}, not an Ed25519 key; make one with edge-export keygen")
    return key


def load_public_key(path: str | os.PathLike) -> "Ed25519PublicKey":
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    data = _read_key(path)
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as e:
        raise KeyFileError(
            f"trusted key {path} is not a PEM public key ({str(e).splitlines()[0][:120]}); "
            f"pass the {PUBLIC_KEY} that edge-export keygen wrote"
        ) from None
    if not isinstance(key, Ed25519PublicKey):
        raise KeyFileError(f"trusted key {path} is a {type(key).__name__}, not an Ed25519 public key")
    return key


def _read_key(path: str | os.PathLike) -> bytes:
    p = Path(path)
    if not p.is_file():
        raise KeyFileError(f"key file not found: {p}")
    return p.read_bytes()[: 1 << 16]


def generate_keypair(out_dir: str | os.PathLike) -> tuple[Path, Path]:
    """Write a new key pair into ``out_dir``: the private key 0600 (never overwriting one) and the public key."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    out = Path(out_dir)
    priv_path, pub_path = out / PRIVATE_KEY, out / PUBLIC_KEY
    for p in (priv_path, pub_path):
        if p.exists() or p.is_symlink():
            raise KeyFileError(f"{p} exists; a key is never overwritten (choose another --out, or move it away)")
    out.mkdir(parents=True, exist_ok=True)
    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    # O_EXCL: two keygens racing into one folder cannot both write, and nothing existing is truncated.
    fd = os.open(priv_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    os.chmod(priv_path, 0o600)  # the mode is not the umask's call for a secret
    pub = key.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    fd = os.open(pub_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(pub)
    return priv_path, pub_path


def signer_entry(private_key: "Ed25519PrivateKey") -> dict:
    """The manifest's ``signer`` field, written before the manifest is signed."""
    pub = private_key.public_key()
    return {"algorithm": ALGORITHM, "public_key": _raw(pub).hex(), "fingerprint": fingerprint(pub)}


def sign(data: bytes, private_key: "Ed25519PrivateKey") -> bytes:
    return private_key.sign(data)


def verify(data: bytes, signature: bytes | None, signer, where: str) -> None:
    """Check ``signature`` over ``data`` against the key ``signer`` names; a mismatch is a BundleError.

    ``signer`` is the manifest's typed signer (or None for an unsigned manifest).
    """
    if signer is None and signature is None:
        return
    if signer is None:
        raise BundleError(f"{where}: {SIGNATURE} exists but the manifest names no signer; re-export the bundle")
    if signature is None:
        raise BundleError(
            f"{where}: the manifest names signer {signer.fingerprint[:16]}… but {SIGNATURE} is missing; "
            "re-export (and re-sign) the bundle"
        )
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    raw = bytes.fromhex(signer.public_key)
    if hashlib.sha256(raw).hexdigest() != signer.fingerprint:
        raise BundleError(f"{where}: signer fingerprint does not match its public key (tampered); re-export the bundle")
    try:
        Ed25519PublicKey.from_public_bytes(raw).verify(signature, data)
    except InvalidSignature:
        raise BundleError(
            f"{where}: the signature in {SIGNATURE} does not verify (the manifest changed after signing, or it was "
            "signed with another key); re-export and re-sign the bundle"
        ) from None


def trusted_fingerprints(trusted_keys: Iterable[KeySource] | str | os.PathLike | None = None) -> frozenset[str]:
    """Fingerprints of the trusted public keys: ``trusted_keys`` (files or key objects), else $EDGEBC_TRUSTED_KEYS
    (public-key files separated by os.pathsep). An unreadable key file is an error, not silently no trust."""
    from_env = trusted_keys is None
    if from_env:
        trusted_keys = [p for p in os.environ.get(TRUSTED_KEYS_ENV, "").split(os.pathsep) if p]
    elif isinstance(trusted_keys, (str, os.PathLike)):
        trusted_keys = [trusted_keys]
    out = set()
    for k in trusted_keys:
        try:
            pub = load_public_key(k) if isinstance(k, (str, os.PathLike)) else k
        except KeyFileError as e:
            raise KeyFileError(f"{e} (from ${TRUSTED_KEYS_ENV})" if from_env else str(e)) from None
        out.add(fingerprint(pub))
    return frozenset(out)


@dataclass(frozen=True)
class Trust:
    """What a loaded bundle's signature says, and whether its native code may run here."""

    signed: bool
    signer: str | None  # fingerprint of the signing key
    trusted: bool  # signed by one of the trusted keys
    allow_native: bool  # the caller allowed native code whatever the signature

    @property
    def native_ok(self) -> bool:
        return self.trusted or self.allow_native

    @property
    def reason(self) -> str:
        if self.trusted:
            return f"signed by trusted key {self.signer[:16]}…"
        if self.allow_native:
            return "native code allowed by the caller (allow_native)"
        if self.signed:
            return (
                f"signed by {self.signer[:16]}…, which is not a trusted key "
                f"(pass its public key with --trusted-keys or ${TRUSTED_KEYS_ENV})"
            )
        return (
            "the bundle is unsigned (sign it with edge-export --sign KEY and trust the key with --trusted-keys "
            f"or ${TRUSTED_KEYS_ENV}, or pass --allow-native)"
        )

    def to_dict(self) -> dict:
        return asdict(self) | {"native_ok": self.native_ok, "reason": self.reason}


def assess(signer, trusted_keys=None, allow_native: bool = False) -> Trust:
    """The Trust of a bundle whose signature (if any) already verified; ``signer`` as in ``verify``."""
    if signer is None:
        return Trust(False, None, False, bool(allow_native))
    return Trust(True, signer.fingerprint, signer.fingerprint in trusted_fingerprints(trusted_keys), bool(allow_native))
