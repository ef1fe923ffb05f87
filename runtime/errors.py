"""Errors a user can cause, one type per stage; the CLIs turn them into one line and exit 2."""
from __future__ import annotations


class EdgeBCError(Exception):
    """Base of every user-facing edgebc error. The message names the file and the fix."""


class InputError(EdgeBCError, ValueError):
    """An image handed to a policy has the wrong shape, dtype or size."""


class DatasetError(EdgeBCError):
    """A dataset folder or CSV is missing, malformed or inconsistent."""


class BundleError(EdgeBCError):
    """An exported bundle is missing, tampered with, or of an unknown format."""


class ProfileError(EdgeBCError):
    """A device profile TOML is missing or invalid."""


class MissingExtra(EdgeBCError, ImportError):
    """An optional part of edgebc is used but its extra (``pip install edgebc[NAME]``) is not installed."""


class ProviderError(EdgeBCError):
    """An execution provider was asked for and cannot be used (missing, not enabled, or failed its parity check)."""
