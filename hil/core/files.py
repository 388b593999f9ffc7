"""The files a user names: read bounded and from regular files only, written atomically.

Why: a tool that reads "the file beside the one named" with no limit takes the host's
memory when that name is an endless device, and blocks forever when it is a FIFO; a
tool that writes in place leaves a torn or empty file on a full disk, which a reader
may then take for a good one. So every loader reads through :func:`read_bytes` /
:func:`read_text` (a cap per kind of file; a directory, FIFO, device or socket refused
by name before it is opened for reading, and checked again on the open descriptor),
and every output goes through :func:`write_atomic` / :func:`atomic_output` (a temporary
file in the same folder, synced, renamed over the target only when complete; a failure
removes it and names the file and the cause in one line). :func:`refuse_clobber`
keeps an output from overwriting an input.

Layer 0: standard library only.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

__all__ = ["CAPS", "FileRefused", "OutputFailed", "atomic_output", "check_regular",
           "open_regular",
           "read_bytes", "read_text", "refuse_clobber", "write_atomic"]

# the largest file of each kind a tool reads (bytes); well above any real one
CAPS: dict[str, int] = {
    "config": 1 << 20,
    "flight": 1 << 20,
    "spec": 1 << 20,
    "estimates": 1 << 20,
    "parameters": 1 << 20,
    "mode map": 1 << 20,
    "sidecar": 4 << 20,
    "key": 4096,
    "summary": 64 << 20,
    "results": 1 << 30,
    "recording": 4 << 30,
}

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"))


class FileRefused(ValueError):
    """A file a tool will not read: ``str()`` is one line naming it and why."""

    def __init__(self, path: str | os.PathLike, reason: str) -> None:
        super().__init__(f"{os.fspath(path)}: {reason}")
        self.path = os.fspath(path)
        self.reason = reason


class OutputFailed(OSError):
    """An output that could not be written (nothing is left half-written in its place)."""

    def __init__(self, path: str | os.PathLike, reason: str) -> None:
        super().__init__(f"{os.fspath(path)}: not written ({reason})")
        self.path = os.fspath(path)
        self.reason = reason

    def __str__(self) -> str:
        return self.args[0]


def _not_regular(mode: int) -> str | None:
    for test, name in _KINDS:
        if test(mode):
            return name
    return None if stat.S_ISREG(mode) else "an unknown kind of file"


def _cap(kind: str, cap: int | None) -> int:
    if cap is not None:
        return int(cap)
    if kind not in CAPS:
        raise KeyError(f"no size cap for a {kind!r} file")
    return CAPS[kind]


def check_regular(path: str | os.PathLike, kind: str, cap: int | None = None) -> int:
    """The size of ``path`` if it is a regular file (through symlinks) no larger than the
    cap of its ``kind``; else :class:`FileRefused`. Nothing is opened."""
    limit = _cap(kind, cap)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FileRefused(path, f"{kind} file not found") from None
    except OSError as exc:
        raise FileRefused(path, f"cannot be read ({exc.strerror or exc})") from None
    what = _not_regular(st.st_mode)
    if what is not None:
        raise FileRefused(path, f"is {what}, not a regular file")
    if st.st_size > limit:
        raise FileRefused(path, f"{st.st_size} bytes is larger than the {limit}-byte cap "
                                f"on {kind} files")
    return int(st.st_size)


def read_bytes(path: str | os.PathLike, kind: str, cap: int | None = None) -> bytes:
    """The contents of a regular file of ``kind``, never more than its cap: checked by
    name first, opened non-blocking (a FIFO swapped in meanwhile cannot block) and
    checked again on the descriptor, read to at most cap + 1 bytes."""
    limit = _cap(kind, cap)
    check_regular(path, kind, limit)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as exc:
        raise FileRefused(path, f"cannot be read ({exc.strerror or exc})") from None
    try:
        what = _not_regular(os.fstat(fd).st_mode)
        if what is not None:
            raise FileRefused(path, f"is {what}, not a regular file")
        chunks, n = [], 0
        while n <= limit:
            b = os.read(fd, min(1 << 20, limit + 1 - n))
            if not b:
                break
            chunks.append(b)
            n += len(b)
    except OSError as exc:
        raise FileRefused(path, f"cannot be read ({exc.strerror or exc})") from None
    finally:
        os.close(fd)
    if n > limit:
        raise FileRefused(path, f"larger than the {limit}-byte cap on {kind} files")
    return b"".join(chunks)


def open_regular(path: str | os.PathLike, kind: str, cap: int | None = None) -> BinaryIO:
    """A regular file of ``kind`` (at most its cap) opened for reading in binary, for a
    reader that takes it piecewise (a recording): the checks of :func:`read_bytes`,
    nothing read yet."""
    limit = _cap(kind, cap)
    check_regular(path, kind, limit)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as exc:
        raise FileRefused(path, f"cannot be read ({exc.strerror or exc})") from None
    st = os.fstat(fd)
    what = _not_regular(st.st_mode)
    if what is not None or st.st_size > limit:
        os.close(fd)
        raise FileRefused(path, f"is {what}, not a regular file" if what else
                          f"{st.st_size} bytes is larger than the {limit}-byte cap on "
                          f"{kind} files")
    return os.fdopen(fd, "rb")


def read_text(path: str | os.PathLike, kind: str, cap: int | None = None) -> str:
    """:func:`read_bytes` decoded as UTF-8 (anything else refused in one line)."""
    data = read_bytes(path, kind, cap)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FileRefused(path, f"not UTF-8 text (byte {exc.start})") from None


def _reason(exc: OSError) -> str:
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return "the disk is full"
    return exc.strerror or str(exc)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, mode: int = 0o644) -> Iterator[BinaryIO]:
    """A file object to write ``path`` through, whole or not at all: a temporary file in
    the same folder, flushed, synced and renamed over ``path`` when the block ends; the
    folder synced. Any failure (a full disk, a folder that is a file, no permission, an
    exception in the block) removes the temporary file; an ``OSError`` becomes
    :class:`OutputFailed` naming ``path`` and the cause, in one line."""
    p = Path(path)
    if p.is_dir():
        raise OutputFailed(p, "is a directory")
    parent = p.parent if str(p.parent) else Path(".")
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{p.name}.", suffix=".part")
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fchmod(fh.fileno(), mode)
            os.fsync(fh.fileno())
        os.replace(tmp, p)
        tmp = None
        with contextlib.suppress(OSError):  # the rename's own durability, where possible
            dfd = os.open(parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
    except OSError as exc:
        if isinstance(exc, OutputFailed):
            raise
        raise OutputFailed(p, _reason(exc)) from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def write_atomic(path: str | os.PathLike, data: bytes | str, mode: int = 0o644) -> None:
    """Write ``data`` to ``path`` whole or not at all (:func:`atomic_output`)."""
    blob = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    with atomic_output(path, mode) as fh:
        fh.write(blob)


def refuse_clobber(output: str | os.PathLike, inputs: list[str | os.PathLike]) -> None:
    """:class:`FileRefused` when ``output`` is (or links to) one of ``inputs``."""
    out = Path(output)
    if not out.exists():
        return
    for src in inputs:
        with contextlib.suppress(OSError):
            if Path(src).exists() and os.path.samefile(out, src):
                raise FileRefused(out, f"is the input {os.fspath(src)}; an output must not "
                                       "overwrite what it was made from")
