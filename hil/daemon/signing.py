"""MAVLink 2 message signing for the command link: key files and the accept policy.

Why: the MAVLink port arms and kills a robot. On a shared lab network anyone can send
a COMMAND_LONG; signing (a SHA-256 MAC over each packet with a 32-byte shared key
plus a 48-bit timestamp against replay) makes the daemon obey only holders of the key.

Key file: 32 bytes, either raw (exactly 32 bytes) or 64 hex digits (whitespace
ignored). It must not be readable by group or others (like ssh keys): a key others
can read is refused. :func:`generate_key` creates one with mode 0600.

Link setup (also in docs/daemon.md):

* daemon: ``[mavlink] signing_key = "/etc/robobee-hil/mavlink.key"`` (or
  ``hil-run --mavlink-key FILE``); create it with
  ``python -c "from hil.daemon.signing import generate_key; generate_key('FILE')"``.
* pymavlink client: ``conn.setup_signing(load_key('FILE'), sign_outgoing=True)``.
* MAVProxy: ``signing key`` takes a passphrase and uses sha256(passphrase) as the key.
  To share one with MAVProxy, write the key with
  ``write_key(FILE, key_from_passphrase("phrase"))`` and run ``signing setup phrase``
  in MAVProxy (``signing key phrase`` on later sessions).
* QGroundControl / MAVSDK take the 32-byte key (hex) in their signing settings.

Policy when signing is on: outgoing packets are signed; incoming packets must carry a
valid signature, except the message ids in ``allow_unsigned`` (by default only
HEARTBEAT and RADIO_STATUS, which carry no command, so an unsigned ground station is
still seen). Every refused packet is counted (unsigned vs bad signature) and a refused
command is answered with COMMAND_ACK DENIED by the endpoint.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mav

from hil.core.keys import (  # noqa: F401  (the link's key files: one rule for every key)
    KEY_LEN,
    MAX_KEY_FILE,
    KeyFileError,
    generate_key,
    load_key,
    write_key,
)

#: Messages accepted unsigned while signing is on: they command nothing.
DEFAULT_ALLOW_UNSIGNED: frozenset[int] = frozenset({
    mav.MAVLINK_MSG_ID_HEARTBEAT,
    mav.MAVLINK_MSG_ID_RADIO_STATUS,
})


def key_from_passphrase(passphrase: str) -> bytes:
    """The key MAVProxy's ``signing setup PASSPHRASE`` uses: sha256 of the passphrase."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


@dataclass
class SigningStats:
    """Counters of what signing refused (read by SYS_STATUS and tests)."""

    refused_unsigned: int = 0
    refused_bad_signature: int = 0
    refused_commands: int = 0
    refused_by_msgid: dict[int, int] = field(default_factory=dict)

    @property
    def refused(self) -> int:
        return self.refused_unsigned + self.refused_bad_signature


def enable(mavobj: Any, key: bytes, link_id: int = 0,
           allow_unsigned: Iterable[int] = DEFAULT_ALLOW_UNSIGNED) -> None:
    """Turn signing on for a pymavlink ``MAVLink`` parser/encoder (``conn.mav``).

    Outgoing packets are signed; an incoming packet without a valid signature is
    rejected by pymavlink (it surfaces as BAD_DATA "Invalid signature") unless its
    message id is in ``allow_unsigned``.
    """
    if len(key) != KEY_LEN:
        raise KeyFileError(f"key must be {KEY_LEN} bytes, got {len(key)}")
    allowed = frozenset(int(m) for m in allow_unsigned)
    s = mavobj.signing
    s.secret_key = bytes(key)
    s.sign_outgoing = True
    s.link_id = int(link_id) & 0xFF
    s.allow_unsigned_callback = lambda _mav, msgid: msgid in allowed
    # 10 us units since 2015-01-01, as the spec asks; must not go backwards across
    # restarts, which wall-clock time gives as long as the clock is sane.
    import time

    s.timestamp = max(s.timestamp, int((time.time() - 1420070400) * 100_000))


def classify_rejected(raw: bytes | bytearray) -> tuple[int | None, bool]:
    """``(msgid, was_signed)`` of a packet pymavlink rejected, read from its v2 header."""
    if len(raw) < 10 or raw[0] != mav.PROTOCOL_MARKER_V2:
        return None, False
    signed = bool(raw[2] & mav.MAVLINK_IFLAG_SIGNED)
    msgid = raw[7] | (raw[8] << 8) | (raw[9] << 16)
    return msgid, signed
