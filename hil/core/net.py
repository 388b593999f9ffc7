"""UDP from compiled code: non-blocking ``recvfrom`` / ``sendto`` on a socket's fd.

Why: the whole 10 kHz loop is one nopython function, so receiving the Vicon stream
must not go back to Python (``socket.recvmsg_into`` builds a tuple per datagram).
The libc symbols are declared as numba external functions (cacheable, see
hil/core/clock.py); the socket itself is created, bound and configured in Python and
only its file descriptor enters the loop.

Source filtering happens here too: every datagram's ``sockaddr_in`` is compared
against an allowlist of (address, netmask) pairs before the parser sees a byte.
Addresses are kept in network byte order as they sit in ``sockaddr_in``.
"""

from __future__ import annotations

import ctypes.util
import ipaddress
import socket
from collections.abc import Iterable

import llvmlite.binding as llvm_binding
import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

_libc_path = ctypes.util.find_library("c") or "libc.so.6"
llvm_binding.load_library_permanently(_libc_path)

MSG_DONTWAIT = 0x40  # Linux <sys/socket.h>
SOCKADDR_IN_SIZE = 16

# ssize_t recvfrom(int fd, void *buf, size_t n, int flags, struct sockaddr *a, socklen_t *l)
_recvfrom = types.ExternalFunction(
    "recvfrom",
    types.intp(types.int32, types.voidptr, types.uintp, types.int32, types.voidptr,
               types.voidptr))
# ssize_t sendto(int fd, const void *buf, size_t n, int flags, const struct sockaddr *a,
#                socklen_t l)
_sendto = types.ExternalFunction(
    "sendto",
    types.intp(types.int32, types.voidptr, types.uintp, types.int32, types.voidptr,
               types.uint32))


@intrinsic
def _data_ptr(typingctx, arr):
    """``void *`` to an array's first element (no copy, no allocation)."""
    if not isinstance(arr, types.Array):
        return None
    sig = types.voidptr(arr)

    def codegen(context, builder, signature, args):
        ary = context.make_array(arr)(context, builder, args[0])
        return builder.bitcast(ary.data, cgutils.voidptr_t)

    return sig, codegen


@njit(cache=True, nogil=True)
def recv_nowait(fd: int, buf: np.ndarray, addr: np.ndarray, addrlen: np.ndarray) -> int:
    """One datagram into ``buf`` if one is waiting: its size, or -1 (none / error).

    ``addr`` is a uint8[16] sockaddr_in the sender's address lands in; ``addrlen`` a
    uint32[1] scratch. A datagram larger than ``buf`` is truncated by the kernel;
    the caller sees ``buf.size`` bytes and the parser judges them.
    """
    addrlen[0] = SOCKADDR_IN_SIZE
    return _recvfrom(np.int32(fd), _data_ptr(buf), buf.size, np.int32(MSG_DONTWAIT),
                     _data_ptr(addr), _data_ptr(addrlen))


@njit(cache=True, nogil=True)
def send_to(fd: int, buf: np.ndarray, nbytes: int, dest: np.ndarray) -> int:
    """Send ``nbytes`` of ``buf`` to the sockaddr_in ``dest`` (uint8[16]); bytes sent or -1."""
    return _sendto(np.int32(fd), _data_ptr(buf), nbytes, np.int32(MSG_DONTWAIT),
                   _data_ptr(dest), np.uint32(SOCKADDR_IN_SIZE))


@njit(cache=True, nogil=True)
def source_allowed(addr: np.ndarray, allow: np.ndarray) -> bool:
    """True if the sockaddr_in's IPv4 address matches a row (address, mask) of ``allow``."""
    if addr[0] != 2 or addr[1] != 0:  # AF_INET, little-endian sa_family
        return False
    a = (np.uint32(addr[4]) << 24) | (np.uint32(addr[5]) << 16) | (
        np.uint32(addr[6]) << 8) | np.uint32(addr[7])
    for i in range(allow.shape[0]):
        if (a & allow[i, 1]) == (allow[i, 0] & allow[i, 1]):
            return True
    return False


def allowlist_array(entries: str | Iterable[str]) -> np.ndarray:
    """Parse ``"127.0.0.1,10.0.0.0/24"`` (or a list) into uint32[n, 2] (address, mask)."""
    if isinstance(entries, str):
        entries = [e.strip() for e in entries.split(",") if e.strip()]
    rows = []
    for e in entries:
        net = ipaddress.ip_network(e, strict=False)
        if net.version != 4:
            raise ValueError(f"allowlist entry {e!r}: only IPv4 is supported")
        rows.append((int(net.network_address), int(net.netmask)))
    if not rows:
        raise ValueError("the source allowlist is empty: no datagram could be accepted")
    return np.array(rows, dtype=np.uint32)


def sockaddr_in(host: str, port: int) -> np.ndarray:
    """A sockaddr_in for (host, port) as uint8[16], for ``send_to``."""
    a = np.zeros(SOCKADDR_IN_SIZE, np.uint8)
    a[0] = socket.AF_INET & 0xFF
    a[1] = socket.AF_INET >> 8
    a[2] = (port >> 8) & 0xFF
    a[3] = port & 0xFF
    a[4:8] = np.frombuffer(socket.inet_aton(host), np.uint8)
    return a


def udp_socket(bind_host: str = "127.0.0.1", port: int = 0, rcvbuf: int = 1 << 20
               ) -> socket.socket:
    """A non-blocking UDP socket bound to ``bind_host:port`` (loopback by default)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.bind((bind_host, port))
    s.setblocking(False)
    return s
