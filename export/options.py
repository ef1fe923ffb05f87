"""The export options every kind of bundle takes, read once from edge-export's parsed arguments."""
from __future__ import annotations

#: Keyword arguments shared by ``export_bundle`` and the bring-your-own exports, named as edge-export's flags.
SHARED_OPTIONS = ("int8", "calib", "calib_method", "calib_size", "parity", "parity_size", "min_agreement", "name")


def shared_options(args) -> dict:
    """The shared keyword arguments from parsed edge-export arguments (``--sign`` becomes ``sign_key``)."""
    return {k: getattr(args, k) for k in SHARED_OPTIONS} | {"sign_key": args.sign}
