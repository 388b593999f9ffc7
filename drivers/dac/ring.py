"""The compiled DAC output ring: the one buffer the 10 kHz tick writes DAC codes into.

Every DAC backend owns one ``int64`` array laid out as below; the tick calls
:func:`dac_write` on it (compiled, never blocks, never allocates) and the backend's
consumer (a drain thread, the loopback world in this or another process, or nobody for
``null``) reads samples back with :func:`ring_read`. The array may live in ordinary
memory or in ``multiprocessing.shared_memory``; the protocol is the same.

Layout (all ``int64``)::

    [0 .. HDR)            header, see the H_* indices
    [HDR .. HDR+n_ch)     safe codes (what a consumer outputs when the ring is not armed)
    then n_slots slots of SLOT(n_ch) = 2 + n_ch words: [seq, tick, code_0 .. code_{n-1}]

Single producer, any number of independent consumers, lossy: the writer never waits;
when a consumer falls more than ``n_slots`` samples behind it loses the oldest ones
and counts them. Each slot is a seqlock: for sample number ``n`` (0-based) the writer
stores ``seq = 2n+1`` (writing), then the data, then ``seq = 2n+2`` (complete); a
reader accepts the slot only if it reads the same even ``seq`` before and after
copying the data, so it never sees a torn sample. Compiler/CPU fences order the
stores (release) and loads (acquire).

``H_ARMED`` gates the compiled path: :func:`dac_write` publishes nothing and returns
``-1`` unless the driver armed the ring, and a consumer must output the safe codes
whenever ``H_ARMED`` is 0, whatever the ring holds (so ``safe()`` wins even against a
write already in flight).
"""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.extending import intrinsic, overload

from hil.core.fields import Layout

MAGIC = 0x48494C444143  # "HILDAC"
VERSION = 1

RING_HEADER = Layout("H_", (
    ("magic", 1),
    ("version", 1),
    ("nslots", 1),
    ("nch", 1),
    ("wseq", 1, "samples published so far (also the null backend's write count)"),
    ("last_tick", 1, "tick stamp of the newest published sample"),
    ("armed", 1, "1 while the driver is ACTIVE; consumers output safe codes when 0"),
    ("refused", 1, "compiled writes refused because the ring was not armed"),
    ("safe_count", 1, "how many times safe() ran (diagnostics)"),
    # The driver-health word, any backend's: a backend that fails (a bus error, a lost
    # board, a failed hook) sets non-zero error bits here, in its own meaning (the
    # ``can`` backend's ERR_* bits, drivers.dac.can_protocol), and clears them only once
    # it has recovered. The safety supervisor reads it every tick and latches the cut-off
    # cause ``driver-error`` while it is non-zero; a backend that never fails leaves it 0.
    ("driver_error", 1, "the backend's health word: 0 healthy, else its error bits"),
    ("pub_every", 1, "a parameter ring's publish period in ticks (drivers.dac.waveform)"),
    ("pub_src", 1, "a parameter ring's source words: PUB_ACTIVE or PUB_TARGET"),
), size=16)  # room to grow
H_MAGIC = RING_HEADER.MAGIC
H_VERSION = RING_HEADER.VERSION
H_NSLOTS = RING_HEADER.NSLOTS
H_NCH = RING_HEADER.NCH
H_WSEQ = RING_HEADER.WSEQ
H_LAST_TICK = RING_HEADER.LAST_TICK
H_ARMED = RING_HEADER.ARMED
H_REFUSED = RING_HEADER.REFUSED
H_SAFE_COUNT = RING_HEADER.SAFE_COUNT
H_DRIVER_ERROR = RING_HEADER.DRIVER_ERROR
# the amplifier's fault line on a sampled backend (loopback: the world's amplifier
# model, a real board's FAULT pin): its watchdog tripped and latched. Set by whoever
# watches the amplifier, cleared by the driver's clear_fault(); the amplifier resets its
# latch when it sees the bit cleared. (The CAN backend's own bits are in can_protocol.)
ERR_AMP_TRIPPED = 1 << 8
H_PUB_EVERY = RING_HEADER.PUB_EVERY
H_PUB_SRC = RING_HEADER.PUB_SRC
HDR = RING_HEADER.size

SLOT = Layout("SL_", (
    ("seq", 1, "seqlock: odd while the writer fills the slot"),
    ("tick", 1, "tick stamp of the sample"),
))
SL_SEQ = SLOT.SEQ
SL_TICK = SLOT.TICK
SL_CODES = SLOT.size  # then n_ch codes

# ring_read return values (>= 0 is the tick stamp of the sample read)
READ_EMPTY = -1
READ_DISARMED = -2


def slot_words(n_channels: int) -> int:
    """Words per slot for ``n_channels`` channels."""
    return SL_CODES + n_channels


def ring_words(n_channels: int, n_slots: int) -> int:
    """Total length of the ring array."""
    return HDR + n_channels + n_slots * slot_words(n_channels)


def init_ring(buf: np.ndarray, n_channels: int, n_slots: int, safe_codes) -> np.ndarray:
    """Format ``buf`` (int64, length :func:`ring_words`) as an empty, disarmed ring."""
    if buf.dtype != np.int64 or buf.shape[0] != ring_words(n_channels, n_slots):
        raise ValueError("ring buffer must be int64 of length ring_words(n_channels, n_slots)")
    safe = np.asarray(safe_codes, dtype=np.int64)
    if safe.shape != (n_channels,):
        raise ValueError(f"need {n_channels} safe codes, got {safe.shape}")
    buf[:] = 0
    buf[H_VERSION] = VERSION
    buf[H_NSLOTS] = n_slots
    buf[H_NCH] = n_channels
    buf[H_LAST_TICK] = -1
    buf[HDR : HDR + n_channels] = safe
    buf[H_MAGIC] = MAGIC  # last: a reader attaching early sees an unformatted ring
    return buf


def new_ring(n_channels: int, n_slots: int, safe_codes) -> np.ndarray:
    """A formatted ring in ordinary memory."""
    return init_ring(
        np.zeros(ring_words(n_channels, n_slots), np.int64), n_channels, n_slots, safe_codes
    )


def new_cursor() -> np.ndarray:
    """A consumer's private read position: [next sample number, samples lost]."""
    return np.zeros(2, np.int64)


@intrinsic
def _fence_release(typingctx):
    sig = types.void()

    def codegen(context, builder, signature, args):
        builder.fence("release")
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _fence_acquire(typingctx):
    sig = types.void()

    def codegen(context, builder, signature, args):
        builder.fence("acquire")
        return context.get_dummy_value()

    return sig, codegen


def release_fence() -> None:
    """Order earlier stores before later ones (no-op in the interpreter)."""


def acquire_fence() -> None:
    """Order earlier loads before later ones (no-op in the interpreter)."""


@overload(release_fence)
def _ov_release_fence():
    def impl():
        _fence_release()

    return impl


@overload(acquire_fence)
def _ov_acquire_fence():
    def impl():
        _fence_acquire()

    return impl


@njit(cache=True)
def dac_write(buf: np.ndarray, codes: np.ndarray, tick: int) -> int:
    """Publish one sample of ``codes`` stamped ``tick``; returns its sequence number.

    Returns -1 (and counts the refusal) when the ring is not armed. Never blocks.
    """
    if buf[H_ARMED] == 0:
        buf[H_REFUSED] += 1
        return -1
    n_ch = buf[H_NCH]
    n = buf[H_WSEQ]
    base = HDR + n_ch + (n % buf[H_NSLOTS]) * (SL_CODES + n_ch)
    buf[base + SL_SEQ] = 2 * n + 1
    release_fence()
    buf[base + SL_TICK] = tick
    for i in range(n_ch):
        buf[base + SL_CODES + i] = codes[i]
    release_fence()
    buf[base + SL_SEQ] = 2 * n + 2
    buf[H_LAST_TICK] = tick
    release_fence()
    buf[H_WSEQ] = n + 1
    return n


@njit(cache=True)
def driver_failed(buf: np.ndarray) -> bool:
    """True when the driver owning ring ``buf`` has set its health word (H_DRIVER_ERROR)."""
    return buf[H_DRIVER_ERROR] != 0


@njit(cache=True)
def write_safe(buf: np.ndarray, tick: int) -> None:
    """Disarm the ring and publish the safe codes as the newest sample."""
    buf[H_ARMED] = 0
    release_fence()
    n_ch = buf[H_NCH]
    n = buf[H_WSEQ]
    base = HDR + n_ch + (n % buf[H_NSLOTS]) * (SL_CODES + n_ch)
    buf[base + SL_SEQ] = 2 * n + 1
    release_fence()
    buf[base + SL_TICK] = tick
    for i in range(n_ch):
        buf[base + SL_CODES + i] = buf[HDR + i]
    release_fence()
    buf[base + SL_SEQ] = 2 * n + 2
    buf[H_LAST_TICK] = tick
    buf[H_SAFE_COUNT] += 1
    release_fence()
    buf[H_WSEQ] = n + 1


@njit(cache=True)
def ring_peek_tick(buf: np.ndarray, cursor: np.ndarray) -> int:
    """The tick stamp of the next unread complete sample, without consuming it.

    READ_EMPTY when nothing new is complete (or the slot is being rewritten),
    READ_DISARMED when not armed, and 0 ("due") when the position was overwritten, so
    the ``ring_read`` that follows skips to the oldest sample still held. Lets a
    consumer that runs late take only the samples due by its own tick.
    """
    if buf[H_ARMED] == 0:
        return READ_DISARMED
    n_ch = buf[H_NCH]
    n = cursor[0]
    base = HDR + n_ch + (n % buf[H_NSLOTS]) * (SL_CODES + n_ch)
    s1 = buf[base + SL_SEQ]
    acquire_fence()
    if s1 != 2 * n + 2:
        return READ_EMPTY if s1 < 2 * n + 2 else 0
    tick = buf[base + SL_TICK]
    acquire_fence()
    if buf[base + SL_SEQ] != s1:
        return READ_EMPTY
    return tick


@njit(cache=True)
def ring_read(buf: np.ndarray, cursor: np.ndarray, out: np.ndarray) -> int:
    """Copy the next unread sample into ``out``; returns its tick stamp.

    Returns READ_EMPTY when nothing new is complete, READ_DISARMED (with the safe
    codes in ``out``) when the ring is not armed. Samples overwritten before they were
    read are skipped and counted in ``cursor[1]``.
    """
    n_ch = buf[H_NCH]
    if buf[H_ARMED] == 0:
        for i in range(n_ch):
            out[i] = buf[HDR + i]
        # drop what is queued: a consumer must not replay old drive after safe()
        w = buf[H_WSEQ]
        if w > cursor[0]:
            cursor[0] = w
        return READ_DISARMED
    n_slots = buf[H_NSLOTS]
    sw = SL_CODES + n_ch
    for _attempt in range(4):
        n = cursor[0]
        base = HDR + n_ch + (n % n_slots) * sw
        s1 = buf[base + SL_SEQ]
        acquire_fence()
        if s1 < 2 * n + 2:
            return READ_EMPTY  # not written yet, or being written
        if s1 > 2 * n + 2:
            # overwritten: jump to the oldest sample still in the ring
            w = buf[H_WSEQ]
            oldest = w - n_slots + 1
            if oldest <= n:
                oldest = n + 1
            cursor[1] += oldest - n
            cursor[0] = oldest
            continue
        tick = buf[base + SL_TICK]
        for i in range(n_ch):
            out[i] = buf[base + SL_CODES + i]
        acquire_fence()
        if buf[base + SL_SEQ] == s1:
            cursor[0] = n + 1
            return tick
    return READ_EMPTY
