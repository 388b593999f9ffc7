"""Key files for signing: 32 bytes, raw or hex, in a file only its owner can read.

Why its own module: the MAVLink link (``hil.daemon.signing``) and the flight recordings
(``hil.rig.recording_seal``, an HMAC over a recording's digest) sign with the same kind
of lab key, so a lab keeps one key file and one rule for it.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

KEY_LEN = 32


class KeyFileError(ValueError):
    """The key file is missing, malformed or readable by others."""


def _decode(data: bytes, where: str) -> bytes:
    if len(data) == KEY_LEN:
        return bytes(data)
    text = b"".join(data.split())
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise KeyFileError(
        f"{where}: expected 32 raw bytes or 64 hex digits, got {len(data)} bytes")


MAX_KEY_FILE = 1024  # 32 bytes raw or 64 hex digits and a newline; room for whitespace


def load_key(path: str | Path, check_mode: bool = True) -> bytes:
    """The 32-byte key in ``path`` (raw or hex); refused if group/other can read it."""
    p = Path(path)
    try:
        st = p.stat()
        if not p.is_file():
            raise KeyFileError(f"{p}: not a regular file")
        with p.open("rb") as f:
            data = f.read(MAX_KEY_FILE + 1)  # bounded: never read /dev/zero to the end
    except OSError as e:
        raise KeyFileError(f"{p}: {e.strerror or e}") from e
    if len(data) > MAX_KEY_FILE:
        raise KeyFileError(f"{p}: more than {MAX_KEY_FILE} bytes is not a key file")
    if check_mode and st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(f"{p}: mode {stat.S_IMODE(st.st_mode):04o} lets others read the "
                           f"key; chmod 600 {p}")
    return _decode(data, str(p))


def write_key(path: str | Path, key: bytes, overwrite: bool = False) -> Path:
    """Write ``key`` as hex to a new file created with mode 0600 (never wider)."""
    if len(key) != KEY_LEN:
        raise KeyFileError(f"key must be {KEY_LEN} bytes, got {len(key)}")
    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError as e:
        raise KeyFileError(f"{p}: exists; refusing to overwrite a key") from e
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, key.hex().encode("ascii") + b"\n")
        os.fsync(fd)
    finally:
        os.close(fd)
    return p


def generate_key(path: str | Path) -> bytes:
    """Create ``path`` (mode 0600, must not exist) holding a fresh random key; return it."""
    key = os.urandom(KEY_LEN)
    write_key(path, key)
    return key
