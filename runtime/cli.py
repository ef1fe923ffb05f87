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

    if disable is None:
        disable = not (sys.stderr.isatty() or os.environ.get("EDGEBC_PROGRESS") == "1")
    try:
        from tqdm.auto import tqdm
    except ImportError:  # tqdm is the `progress` extra: without it the work runs the same, with no bar
        return _NoBar(iterable, total=total)
    return tqdm(iterable, desc=desc, total=total, disable=disable, dynamic_ncols=True, leave=False, **kw)


class _NoBar:
    """What ``progress`` returns without tqdm: iterates, counts, and accepts tqdm's calls without drawing."""

    def __init__(self, iterable=None, total=None):
        self.iterable, self.total, self.n = iterable, total, 0

    def __iter__(self):
        for x in self.iterable if self.iterable is not None else ():
            self.n += 1
            yield x

    def __len__(self):
        return self.total if self.total is not None else len(self.iterable)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def update(self, n=1):
        self.n += n

    def set_postfix_str(self, *a, **k):
        pass

    set_postfix = set_description = set_description_str = refresh = close = write = set_postfix_str
