"""CLOCK_MONOTONIC reads and absolute sleeps callable from compiled (nopython) code.

Why this shape: the 10 kHz loop is one numba ``njit(nogil=True)`` function, so the
clock must be callable from inside it, cost tens of ns, allocate nothing, and be
cacheable (``cache=True``) so a daemon start does not spend seconds recompiling.

How:
- ``clock_gettime`` and ``clock_nanosleep`` are the libc symbols, declared as
  ``numba.types.ExternalFunction``. libc is made visible to LLVM's symbol resolver
  with ``llvmlite.binding.load_library_permanently``. The compiled code refers to the
  symbol by name, so numba's on-disk cache can store and reload it (a ctypes function
  object used as a global is baked in as a raw address and disables caching).
- The ``struct timespec`` (two int64 on Linux x86-64/aarch64: ``tv_sec``, ``tv_nsec``)
  lives in a two-slot int64 stack buffer created by the tiny ``_stack_timespec``
  intrinsic, an ``alloca`` in the *caller's* frame, so the buffer is "preallocated"
  with no heap allocation, no global mutable state, and it is safe to use from
  several threads at once (e.g. the loop and a monitor). A module-level NumPy
  array would not do: numba freezes global arrays into the compiled code as
  read-only constants.

Everything here is in integer nanoseconds (int64 holds ~292 years).
"""

from __future__ import annotations

import ctypes
import ctypes.util

import llvmlite.binding as llvm_binding
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

CLOCK_MONOTONIC = 1  # <time.h>, Linux
TIMER_ABSTIME = 1  # clock_nanosleep flag: the timespec is an absolute time
EINTR = 4  # clock_nanosleep returns the error number (it does not set errno)
NS_PER_S = 1_000_000_000

_libc_path = ctypes.util.find_library("c") or "libc.so.6"
llvm_binding.load_library_permanently(_libc_path)

_timespec_ptr = types.CPointer(types.int64)
# int clock_gettime(clockid_t clk, struct timespec *tp)
_clock_gettime = types.ExternalFunction(
    "clock_gettime", types.int32(types.int32, _timespec_ptr)
)
# int clock_nanosleep(clockid_t clk, int flags, const struct timespec *req,
#                     struct timespec *rem)
_clock_nanosleep = types.ExternalFunction(
    "clock_nanosleep", types.int32(types.int32, types.int32, _timespec_ptr, _timespec_ptr)
)


@intrinsic
def _stack_timespec(typingctx):
    """A pointer to two int64 on the caller's stack (a ``struct timespec``)."""
    sig = _timespec_ptr()

    def codegen(context, builder, signature, args):
        return cgutils.alloca_once(builder, context.get_value_type(types.int64), size=2)

    return sig, codegen


@njit(cache=True, nogil=True)
def monotonic_ns() -> int:
    """CLOCK_MONOTONIC now, in ns (same clock as Python's ``time.monotonic_ns``)."""
    ts = _stack_timespec()
    _clock_gettime(CLOCK_MONOTONIC, ts)
    return ts[0] * NS_PER_S + ts[1]


@njit(cache=True, nogil=True)
def sleep_until_ns(deadline_ns: int) -> int:
    """Sleep until CLOCK_MONOTONIC >= ``deadline_ns`` (absolute, so no drift).

    Restarts after signal interruptions (EINTR). Returns 0, or the error number
    from ``clock_nanosleep`` (e.g. EINVAL) without sleeping further. A deadline
    already in the past returns immediately.
    """
    if deadline_ns <= 0:
        return 0
    req = _stack_timespec()
    req[0] = deadline_ns // NS_PER_S
    req[1] = deadline_ns - req[0] * NS_PER_S
    rem = _stack_timespec()
    while True:
        rc = _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, req, rem)
        if rc != EINTR:
            return rc
