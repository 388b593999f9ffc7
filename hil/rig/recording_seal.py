"""What a real-time recording's digest covers, and the optional lab-key signature over it.

Why: a recording replays "identical" only if every byte that shaped the flight is the
one written. The digest (format v3) is a sha256 over the format's name, the arrays
(shape, dtype, bytes) and the metadata in one canonical JSON form (keys sorted, no
spaces, ASCII, no NaN), and the file must hold the metadata in exactly that form, so an
edit that parses the same (a duplicate key placed first, whitespace, a key reordered)
is refused as surely as one that changes a value. Duplicate keys are refused at parse.

The digest is not a signature: anyone who can edit the file can recompute it. Replay
therefore also recomputes what it can from the rows (their count, digest and hash,
the cut-off, the datagrams, the final estimates) and compares it with what the
summary claims, but a recomputed digest still hides an edit to what replay does not
recompute (the world-only config keys, the truth-scored RMS). For tamper evidence a
lab signs with its own key: an HMAC-SHA256 over the digest (``hmac_sha256``), with the
same 32-byte key files as MAVLink signing (``hil.core.keys``).
"""

from __future__ import annotations

import hashlib
import hmac
import json
from typing import Any

import numpy as np

from hil.core.jsonsafe import finite

FORMAT_V3 = "robobee-hil realtime recording v3"
SEAL_KEYS = ("sha256", "hmac_sha256")  # the seal itself, not covered by the digest


class SealError(ValueError):
    """The metadata is not what this format allows (one line)."""


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise SealError(f"its metadata has the key {k!r:.40} twice")
        out[k] = v
    return out


def _no_constant(name: str) -> Any:
    raise SealError(f"its metadata holds {name}, which is not JSON")


def loads_strict(raw: bytes) -> Any:
    """JSON with every key once and no NaN/Infinity (SealError, or ValueError from the
    decoder, otherwise)."""
    return json.loads(raw.decode("utf-8"), object_pairs_hook=_no_duplicates,
                      parse_constant=_no_constant)


def canonical(obj: Any) -> bytes:
    """The one byte form of a JSON value: keys sorted, no spaces, ASCII, non-finite
    numbers as null (``finite``)."""
    return json.dumps(finite(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=False).encode("ascii")


def content_digest(*arrays: np.ndarray) -> str:
    """sha256 over the recording's arrays (shape, dtype and bytes of each)."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def digest_v3(arrays: tuple[np.ndarray, ...], meta: dict[str, Any]) -> str:
    """The v3 digest: the format's name, the arrays and the canonical metadata (the
    seal's own keys left out)."""
    body = {k: v for k, v in meta.items() if k not in SEAL_KEYS}
    h = hashlib.sha256(FORMAT_V3.encode() + b"\0")
    h.update(content_digest(*arrays).encode() + b"\0")
    h.update(canonical(body))
    return h.hexdigest()


def sign(digest: str, key: bytes) -> str:
    """HMAC-SHA256 of the digest under a lab key (hex)."""
    return hmac.new(key, digest.encode("ascii"), hashlib.sha256).hexdigest()


def signature_ok(meta: dict[str, Any], key: bytes) -> bool:
    got = meta.get("hmac_sha256")
    return isinstance(got, str) and isinstance(meta.get("sha256"), str) and \
        hmac.compare_digest(got, sign(meta["sha256"], key))
