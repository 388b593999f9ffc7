"""The last line of defence of every command: no user ever sees a traceback.

Exit codes, the same for every ``hil-*`` command:

- 0: done (a flight the operator stopped with SIGINT/SIGTERM included);
- 1: a safety cut-off ended the flight (or, for ``hil-replay``, the replay differs);
- 2: bad input (a config key, a file, an argument): one line naming it;
- 3: an internal error: one line, and the traceback with ``HIL_DEBUG=1``;
- 130: interrupted before anything ran (Ctrl-C).

Each command handles what it expects (bad input, exit 2) itself; :func:`guarded`
turns anything else into exit 3 instead of a stack trace.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from hil.core.config import ConfigError

EXIT_OK, EXIT_CUTOFF, EXIT_BAD_INPUT, EXIT_INTERNAL = 0, 1, 2, 3
DEBUG_ENV = "HIL_DEBUG"


def guarded(prog: str) -> Callable[[Callable[..., int]], Callable[..., int]]:
    """Wrap a command's ``main``: an unexpected exception becomes one line and exit 3
    (re-raised when ``HIL_DEBUG=1``, for a bug report); Ctrl-C becomes exit 130."""

    def wrap(main: Callable[..., int]) -> Callable[..., int]:
        @functools.wraps(main)
        def run(*args: Any, **kwargs: Any) -> int:
            try:
                return main(*args, **kwargs)
            except KeyboardInterrupt:
                print(f"{prog}: interrupted", file=sys.stderr)
                return 130
            except SystemExit:
                raise
            except Exception as exc:
                if os.environ.get(DEBUG_ENV) == "1":
                    raise
                text = str(exc).splitlines()[0] if str(exc) else ""
                print(f"{prog}: internal error: {type(exc).__name__}: {text} (run again "
                      f"with {DEBUG_ENV}=1 for the traceback, and please report it)",
                      file=sys.stderr)
                return EXIT_INTERNAL

        return run

    return wrap


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a bad argument as one line and exit 2, like every other bad input
    (argparse's own prints the usage block first); ``--help`` is unchanged. Subcommand
    parsers made with ``add_subparsers`` are of this class too."""

    def error(self, message: str) -> NoReturn:
        root = self.prog.split()[0]
        print(f"{self.prog}: error: {message} (see {root} --help)", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)


def writable(path: str | None, flag: str) -> None:
    """Refuse, before the flight, an output path that cannot be written (a directory,
    a missing parent): the flight would run and then fail to save."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise ConfigError(flag, f"{p} is a directory; give a file name")
    if not p.parent.is_dir():
        raise ConfigError(flag, f"{p.parent} does not exist")
