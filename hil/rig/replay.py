"""Replay a real-time flight offline through the kernel and compare bit for bit.

The recording holds everything that made the live run what it was: the config,
the flight, the initial estimates, every accepted Vicon datagram with the tick it
arrived in, the external cut-offs (operator kill, timing overload) with their
ticks, and the per-tick log rows. Replaying rebuilds the runtime from the same
``hil.rig.assembly`` code, feeds the same bytes at the same ticks, and must produce the
same rows to the last bit; the first row that differs is reported.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.dac import ring as dac_ring
from hil.core import jsonsafe
from hil.core.config import ConfigError, RigConfig, validate
from hil.core.files import FileRefused, open_regular
from hil.rig.assembly import build_runtime
from hil.rig.loop_stages import EV_N, RC_N, RC_N_EV, ReplayRecord, new_playback
from hil.rig.recording_seal import (
    FORMAT_V3,
    SealError,
    canonical,
    content_digest,
    digest_v3,
    loads_strict,
    signature_ok,
)
from hil.rig.rig_loop import UNBOUNDED, Stages, new_loop_control, rig_loop
from hil.runtime import flightlog
from hil.runtime.control.layout import check_estimates, estimates_dict
from hil.runtime.flight import load_flight
from hil.runtime.safety import CAUSE_NAMES, safety_inputs
from hil.runtime.tick import Runtime, runtime_bundle


class RecordingError(ValueError):
    """The file is not a readable recording."""


@dataclass
class ReplayReport:
    identical: bool
    rows: int
    first_diff_row: int | None
    first_diff_t_s: float | None
    fields: list[str]
    message: str
    claims: list[str] = field(default_factory=list)  # what the summary claims, recomputed, differs
    signature: str = "none"  # "verified", "not checked" (no key given), "none" (unsigned)


def replay_ticks(ticks: np.ndarray, rec: ReplayRecord, R: Runtime, ref: tuple,
                 log: np.ndarray) -> int:
    """Re-run the recorded ticks offline: the same datagrams at the same ticks, through
    the rig's loop with a :class:`~hil.rig.loop_stages.Playback` as its only source.

    No clock, no socket: what made the real-time run non-deterministic (arrival times,
    overruns, operator commands) is in the recording, so the kernel's outputs must
    come out bit for bit identical. ``ref`` is (coef, knots, k_start). Returns rows
    written.
    """
    player = new_playback(ticks, datagrams=rec)
    return rig_loop((0, UNBOUNDED, UNBOUNDED), new_loop_control(), R, ref, (log, np.zeros(32)),
                    *Stages(player=player))


FORMAT_V2 = "robobee-hil realtime recording v2"


def recording_digest(data: dict, meta: dict) -> str:
    """sha256 over everything replay uses: the arrays and the metadata (config, the
    flight's own text, estimates, summary), so no edit anywhere goes unnoticed (v1
    covered the arrays only)."""
    h = hashlib.sha256(content_digest(data["rows"], data["rec_tick"], data["rec_len"],
                                      data["rec_bytes"], data["events"]).encode())
    body = {k: v for k, v in meta.items() if k != "sha256"}
    h.update(json.dumps(body, sort_keys=True, default=jsonsafe.default).encode())
    return h.hexdigest()


def _arrays(data: dict) -> tuple[np.ndarray, ...]:
    return (data["rows"], data["rec_tick"], data["rec_len"], data["rec_bytes"], data["events"])


def _digest_ok(data: dict, meta: dict) -> bool:
    if meta.get("format") == FORMAT_V3:
        return meta.get("sha256") == digest_v3(_arrays(data), meta)
    if meta.get("format") == FORMAT_V2:
        return meta.get("sha256") == recording_digest(data, meta)
    return meta.get("sha256") == content_digest(  # v1: the arrays only
        data["rows"], data["rec_tick"], data["rec_len"], data["rec_bytes"], data["events"])


def _flight_of(meta: dict):
    """The flight the recording flew: its embedded text (v2), else the path (v1)."""
    text = meta.get("flight_toml")
    if text is None:
        try:
            return load_flight(str(meta.get("flight")))
        except ConfigError as exc:
            raise RecordingError(f"the recorded flight does not load: {exc}") from None
    import tomllib

    from hil.runtime.flight import flight_from_dict

    try:
        return flight_from_dict(tomllib.loads(text), meta.get("flight_name", "recorded"))
    except (tomllib.TOMLDecodeError, ValueError, RecursionError) as exc:
        raise RecordingError(f"the embedded flight does not load: {exc}") from None


MEMBERS = ("meta", "rows", "rec_tick", "rec_len", "rec_bytes", "events")
_ZIP_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, struct.error,
               NotImplementedError, RuntimeError, KeyError, OverflowError)


def memory_bytes() -> int:
    """Physical memory of this machine (what bounds a recording this process will read)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not Linux
        return 1 << 34


def _read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo) -> np.ndarray:
    """One ``.npy`` member, its header checked against the bytes the member really holds
    before anything is allocated (a header may claim 10^12 rows in 64 bytes)."""
    with zf.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f"member {info.filename}: .npy version {version} unsupported")
        try:  # numpy parses the header as a Python literal: a flipped byte is any error
            read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                    else np.lib.format.read_array_header_2_0)
            shape, fortran, dtype = read(f)
        except Exception as exc:  # noqa: BLE001 - SyntaxError, TokenError, ValueError, ...
            raise ValueError(f"member {info.filename}: unreadable .npy header "
                             f"({type(exc).__name__})") from None
        if dtype.hasobject or dtype.itemsize == 0:
            raise ValueError(f"member {info.filename}: dtype {dtype} is not plain data")
        n_bytes = math.prod(shape) * dtype.itemsize
        if n_bytes != info.file_size - f.tell():
            raise ValueError(f"member {info.filename}: its header claims {n_bytes} bytes, "
                             f"it holds {info.file_size - f.tell()}")
        buf = np.empty(n_bytes, np.uint8)  # == the member's size, checked above
        if f.readinto(memoryview(buf)) != n_bytes:  # reading to its end checks its CRC-32
            raise EOFError(f"member {info.filename} ends early")
        arr = buf.view(dtype)
        return arr.reshape(shape[::-1]).T if fortran else arr.reshape(shape)


def _read_npz(p: Path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz``, read as a hostile file: a regular file of at most the
    recording cap, only the members a recording has, each no bigger than it says, all
    together within this machine's memory."""
    with open_regular(p, "recording") as fh, zipfile.ZipFile(fh) as zf:
        infos = zf.infolist()
        names = [i.filename for i in infos]
        if len(infos) > len(MEMBERS) or len(set(names)) != len(names):
            raise ValueError(f"{len(infos)} members, not the recording's {len(MEMBERS)}")
        total = 0
        for info in infos:
            if info.filename[:-4] not in MEMBERS or not info.filename.endswith(".npy"):
                raise ValueError(f"unexpected member {info.filename!r:.60}")
            if info.compress_type == zipfile.ZIP_STORED and info.file_size != info.compress_size:
                raise ValueError(f"member {info.filename}: stored sizes disagree")
            if info.compress_type != zipfile.ZIP_STORED and (
                    info.file_size > 1100 * info.compress_size + 4096):  # deflate's ratio
                raise ValueError(f"member {info.filename}: {info.file_size} bytes from "
                                 f"{info.compress_size} compressed is no recording")
            total += info.file_size
        limit = memory_bytes() // 2
        if total > limit:
            raise ValueError(f"its arrays take {total / 2**30:.1f} GiB, more than half this "
                             f"machine's memory ({limit / 2**30:.1f} GiB)")
        return {i.filename[:-4]: _read_member(zf, i) for i in infos}


def load_recording(path: str | Path) -> dict:
    """Read a ``hil-run --log`` recording (npz) into plain arrays and its metadata; a file
    that is not one (truncated, bit-flipped, a header that lies, pickled objects, a
    metadata that is not a JSON object) is a :class:`RecordingError`, one line."""
    p = Path(path)
    try:
        data = _read_npz(p)
    except FileRefused as exc:  # missing, a directory, FIFO, device, past the cap
        raise RecordingError(str(exc)) from None
    except _ZIP_ERRORS as exc:
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise RecordingError(f"{p}: not a robobee-hil recording ({text:.160})") from None
    for key in MEMBERS:
        if key not in data:
            raise RecordingError(f"{p}: missing '{key}'")
    raw = bytes(data.pop("meta"))
    try:
        meta = loads_strict(raw)
    except SealError as exc:  # a key twice: which one would a reader take?
        raise RecordingError(f"{p}: {exc}") from None
    except (ValueError, RecursionError) as exc:  # UnicodeDecodeError, JSONDecodeError
        raise RecordingError(f"{p}: its meta is not JSON ({type(exc).__name__})") from None
    if not isinstance(meta, dict):
        raise RecordingError(f"{p}: its meta is not a JSON object")
    if meta.get("format") == FORMAT_V3 and raw != canonical(meta):
        # every byte counts: the one form v3 writes, so no edit parses "the same"
        raise RecordingError(f"{p}: its meta is not in the canonical form it was written in "
                             "(edited)")
    if data["rows"].ndim != 2 or data["rows"].shape[1] != flightlog.LOG_N:
        raise RecordingError(f"{p}: rows have the wrong shape {data['rows'].shape}")
    if data["rows"].dtype != np.float64:
        raise RecordingError(f"{p}: rows are {data['rows'].dtype}, not float64")
    for key in ("rec_tick", "rec_len", "events"):
        if data[key].dtype.kind not in "iu":
            raise RecordingError(f"{p}: {key} is {data[key].dtype}, not integers")
    if data["rec_bytes"].dtype != np.uint8:
        raise RecordingError(f"{p}: rec_bytes is {data['rec_bytes'].dtype}, not bytes")
    data["meta"] = meta
    return data


def check_meta(meta: dict[str, Any]) -> RigConfig:
    """What replay builds from the metadata, checked as any input is (the sha256 is no
    signature: a re-hashed edit gets this far): the config complete and within the
    schema, the estimates well formed, the asked duration a number; the config checked."""
    cfg = meta.get("config")
    if not isinstance(cfg, dict):
        raise RecordingError("the recorded config is not a table")
    try:
        checked = validate(cfg)  # every key, none unknown, the types, the rules
        if meta.get("estimates") is not None:
            check_estimates(meta["estimates"])
    except ConfigError as exc:
        raise RecordingError(f"the recorded config or estimates: {exc}") from None
    asked = (meta.get("summary") or {}).get("duration_s") if isinstance(
        meta.get("summary") or {}, dict) else "?"
    if asked is not None and (isinstance(asked, bool) or not isinstance(asked, (int, float))
                              or not math.isfinite(asked) or asked <= 0):
        raise RecordingError(f"the recorded duration {asked!r:.40} is not a length")
    for key in ("flight_toml", "flight_name", "flight"):
        if key in meta and not isinstance(meta[key], str):
            raise RecordingError(f"the recorded {key} is not text")
    return checked


def check_bounds(data: dict, rec_bytes: np.ndarray, rxbuf_len: int) -> None:
    """Every length and index the compiled replay will use, checked first: a file is
    hostile until proven otherwise (RecordingError, one line)."""
    tick, length = np.asarray(data["rec_tick"]), np.asarray(data["rec_len"])
    ev = np.asarray(data["events"])
    if tick.ndim != 1 or length.shape != tick.shape:
        raise RecordingError(f"rec_tick {tick.shape} and rec_len {length.shape} disagree")
    if len(tick) and rec_bytes.shape[0] < len(tick):
        raise RecordingError(f"rec_bytes has {rec_bytes.shape[0]} rows for {len(tick)} "
                             f"datagrams")
    if len(length) and not (0 <= int(length.min()) and int(length.max()) <= min(
            rec_bytes.shape[1], rxbuf_len)):
        raise RecordingError(f"a datagram length is outside 0..{rec_bytes.shape[1]}")
    if ev.size and (ev.ndim != 2 or ev.shape[1] != EV_N):
        raise RecordingError(f"events have the shape {ev.shape}, not (n, {EV_N})")
    if not np.all(np.isfinite(np.asarray(data["rows"]))[:, 0]):
        raise RecordingError("a row's time is not finite")


def _tampered(rows: np.ndarray, why: str) -> tuple[np.ndarray, ReplayReport]:
    # checked before a byte reaches compiled code: nothing of it is replayed
    return np.zeros_like(rows), ReplayReport(False, len(rows), None, None, [],
                                             f"TAMPERED: {why} (nothing replayed)")


def replay(data: dict, key: bytes | None = None,
           force: bool = False) -> tuple[np.ndarray, ReplayReport]:
    """Re-run the recording; returns the replayed rows and the comparison.

    ``key``: the lab's key, when the recording must carry a valid signature. ``force``
    replays a v1 recording, whose digest covers its arrays only."""
    meta = data["meta"]
    fmt = meta.get("format")
    if fmt not in (FORMAT_V3, FORMAT_V2) and not force:
        raise RecordingError("an older (v1) recording: its digest covers the arrays only, "
                             "not the config, flight or estimates it replays with; --force "
                             "replays it anyway")
    if not _digest_ok(data, meta):
        return _tampered(data["rows"], "the recording's content does not match its sha256")
    signed = "hmac_sha256" in meta
    if key is not None:
        if not signed:
            raise RecordingError("not signed: it carries no hmac_sha256, and a key was given")
        if not signature_ok(meta, key):
            return _tampered(data["rows"], "its signature does not match the key")
    signature = "verified" if key is not None else "not checked" if signed else "none"
    cfg = check_meta(meta)
    flight = _flight_of(meta)
    dt = cfg["sim"]["dt_s"]
    out_ring = dac_ring.new_ring(3, 64, [0, 0, 0])
    out_ring[dac_ring.H_ARMED] = 1
    asked = (meta.get("summary") or {}).get("duration_s")  # the max-flight-time it flew with
    try:
        r = build_runtime(cfg, flight, meta.get("estimates"), out_ring, duration_s=asked)
    except ValueError as exc:  # ConfigError too: a length the rig refuses
        raise RecordingError(f"the recording does not build: {exc}") from None
    si = safety_inputs()  # all clear: what the live run got from outside is in the events
    rows = data["rows"]
    out = np.zeros_like(rows)
    rec_bytes = data["rec_bytes"]
    if rec_bytes.ndim != 2 or rec_bytes.shape[0] == 0:
        rec_bytes = np.zeros((max(1, len(data["rec_tick"])), 1), np.uint8)
    check_bounds(data, rec_bytes, max(2048, rec_bytes.shape[1]))  # new_playback's buffer
    ticks = np.rint(flightlog.as_records(rows)["t"] / dt).astype(np.int64)
    n_rec = len(data["rec_tick"])
    rec = ReplayRecord(tick=data["rec_tick"].astype(np.int64),
                       len=data["rec_len"].astype(np.int64),
                       bytes=np.ascontiguousarray(rec_bytes, dtype=np.uint8),
                       frame=np.zeros(n_rec, np.int64), dac_ns=np.zeros(n_rec, np.int64),
                       events=data["events"].astype(np.int64).reshape(-1, EV_N),
                       counts=np.zeros(RC_N, np.int64))
    rec.counts[RC_N_EV] = len(data["events"])
    r["si"] = si
    replay_ticks(ticks, rec, runtime_bundle(r), (r["coef"], r["knots"], 0), out)
    rep = compare(rows, out, dt)
    rep.signature = signature
    rep.claims = check_claims(meta, data, estimates_dict(r["cs"]), flight.name)
    if rep.claims:
        rep.identical = False
        rep.message += "; the summary's claims differ: " + "; ".join(rep.claims)
    elif signature == "not checked":
        rep.message += " (signed; the signature not checked: no key given)"
    return out, rep


def check_claims(meta: dict[str, Any], data: dict, estimates: dict[str, Any],
                 flight_name: str) -> list[str]:
    """What the summary claims that replay recomputes, each that differs in one phrase:
    the rows (count, span, digest, hash), the datagrams recorded, the cut-off's cause,
    the final estimates, and the config's own figures it repeats."""
    s = meta.get("summary")
    if not isinstance(s, dict):
        return []
    rows, cfg = data["rows"], meta["config"]
    dt = cfg["sim"]["dt_s"]
    cut = np.flatnonzero(rows[:, flightlog.L_CUTOFF] != 0) if len(rows) else []
    code = int(rows[cut[0], flightlog.L_CUTOFF]) if len(cut) else None
    want: dict[str, Any] = {
        "ticks": len(rows), "sim_s": float(len(rows) * dt),
        "digest": flightlog.digest(rows), "log_hash64": flightlog.log_hash64(rows),
        "datagrams.recorded": len(data["rec_tick"]),
        "estimates": estimates, "flight": flight_name,
        "controller": cfg["controller"]["kind"], "seed": int(cfg["sim"]["seed"]),
        "robot_seed": int(cfg["sim"]["robot_seed"]), "robot": cfg["robot"]["name"],
    }
    if code is not None and 0 <= code < len(CAUSE_NAMES):
        want["cutoff.cause"] = CAUSE_NAMES[code]
    out = []
    for dotted, value in want.items():
        got: Any = s
        for part in dotted.split("."):
            got = got.get(part, _ABSENT) if isinstance(got, dict) else _ABSENT
        if got is _ABSENT:
            continue  # not claimed
        if json.dumps(got, sort_keys=True) != json.dumps(value, sort_keys=True):
            out.append(f"{dotted} {json.dumps(got)[:40]} (replay: {json.dumps(value)[:40]})")
    if code is None and isinstance(s.get("cutoff"), dict):
        out.append("cutoff claimed, none in the rows")
    return out


_ABSENT = object()


def compare(recorded: np.ndarray, replayed: np.ndarray, dt: float) -> ReplayReport:
    """Bitwise comparison row by row (NaN equal to NaN only if the bits are equal)."""
    a = np.ascontiguousarray(recorded).view(np.uint64)
    b = np.ascontiguousarray(replayed).view(np.uint64)
    diff = np.any(a != b, axis=1)
    if not diff.any():
        return ReplayReport(True, len(recorded), None, None, [],
                            f"identical: all {len(recorded)} rows reproduced bit for bit")
    i = int(np.argmax(diff))
    cols = np.nonzero(a[i] != b[i])[0]
    names = [flightlog.column_name(int(c)) for c in cols]
    t = float(recorded[i, flightlog.L_T])
    return ReplayReport(False, len(recorded), i, t, sorted(set(names)),
                        f"DIFFERS at row {i} (t = {t:.4f} s, tick {round(t / dt)}) in "
                        f"{', '.join(sorted(set(names)))}")
