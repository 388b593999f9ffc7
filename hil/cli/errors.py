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
from hil.core.files import FileRefused, OutputFailed, write_atomic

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
            except (FileRefused, OutputFailed, ConfigError) as exc:  # the user's input: one line
                print(f"{prog}: error: {exc}", file=sys.stderr)
                return EXIT_BAD_INPUT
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


class Outputs:
    """The files a command writes once its work is done: each whole or not at all
    (``hil.core.files``), one failing never stopping the others (a summary on a healthy
    disk is still written when another disk is full), every failure one line, and the
    exit code saying so: 2 when nothing was flown, at least 1 when a flight was fine but
    its record was lost."""

    def __init__(self, prog: str) -> None:
        self.prog = prog
        self.failed: list[str] = []

    def write(self, path: str | Path | None, data: str | bytes) -> bool:
        """Write one output (``None``: not asked for); False when it failed."""
        if path is None:
            return True
        return self.run(lambda: write_atomic(path, data))

    def run(self, save: Callable[[], Any]) -> bool:
        """Run one saving step (a recording, an estimates store); False when it failed."""
        try:
            save()
        except (OutputFailed, FileRefused) as exc:
            self.failed.append(str(exc))
            print(f"{self.prog}: error: {exc}", file=sys.stderr)
            return False
        return True

    def exit_code(self, code: int, flown: bool = True) -> int:
        """``code`` when every output was written; else 1 (at least) after a flight, 2
        before one."""
        if not self.failed:
            return code
        if not flown:
            return EXIT_BAD_INPUT
        print(f"{self.prog}: the flight itself ran to its end; {len(self.failed)} of its "
              f"outputs were not written (above)", file=sys.stderr)
        return max(code, EXIT_CUTOFF)
