"""Shared command-line plumbing: one-line errors with exit 2, a progress bar that respects non-TTYs."""
from __future__ import annotations

import argparse
import sys
from typing import Callable, Iterable, Sequence

from .errors import EdgeBCError

EXIT_USAGE = 2


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Show a default only where it says something: not for None/False, nor where the help text names it already."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "(default" in text or "%(default)" in text or action.default in (None, False, argparse.SUPPRESS):
            return text
        return super()._get_help_string(action)


class ArgumentParser(argparse.ArgumentParser):
    """argparse with meaningful defaults shown in --help."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def add_trust_args(parser: argparse.ArgumentParser) -> None:
    """``--trusted-keys`` and ``--allow-native``: which bundles may run native code here (see runtime.signing)."""
    g = parser.add_argument_group("native code in bundles")
    g.add_argument(
        "--trusted-keys",
        metavar="FILE[,FILE]",
        type=lambda s: [p for p in s.split(",") if p],
        default=None,
        help="public keys (edge-export keygen's .pub) whose signed bundles may load their compiled tree library "
        "(default: $EDGEBC_TRUSTED_KEYS, files separated by ':'); other bundles run the portable tree engine",
    )
    g.add_argument(
        "--allow-native",
        action="store_true",
        help="load a bundle's compiled library even if no trusted key signed it (it runs native code as you)",
    )


def trust_kwargs(args: argparse.Namespace) -> dict:
    """The ``trusted_keys``/``allow_native`` keywords of ``runtime.load`` from ``add_trust_args``'s flags."""
    return {"trusted_keys": args.trusted_keys, "allow_native": bool(args.allow_native)}


def run_cli(prog: str, main: Callable[[Sequence[str] | None], int | None], argv: Sequence[str] | None = None) -> int:
    """Run ``main(argv)``; a user error (EdgeBCError, missing file, bad value) becomes one line on stderr and exit 2.

    Unexpected exceptions still print a traceback: they are bugs, and hiding them would hurt.
    """
    try:
        rc = main(argv)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except (EdgeBCError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError) as e:
        print(f"{prog}: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_USAGE
    return int(rc or 0)


def _one_line(e: BaseException) -> str:
    if isinstance(e, OSError) and e.filename is not None:
        msg = f"{e.strerror or e}: {e.filename}"
    else:
        msg = str(e) or type(e).__name__
    return " ".join(msg.split())


def progress(
    iterable: Iterable | None = None, *, desc: str = "", total: int | None = None, disable: bool | None = None, **kw
):
    """A tqdm progress bar on stderr (hidden when stderr is not a terminal unless EDGEBC_PROGRESS=1)."""
    import os

    from tqdm.auto import tqdm

    if disable is None:
        disable = not (sys.stderr.isatty() or os.environ.get("EDGEBC_PROGRESS") == "1")
    return tqdm(iterable, desc=desc, total=total, disable=disable, dynamic_ncols=True, leave=False, **kw)
