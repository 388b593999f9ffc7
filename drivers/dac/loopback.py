"""The ``loopback`` DAC backend: DAC codes to the simulated world, not to hardware.

The driver's ring (see :mod:`drivers.dac.ring`) lives in a :class:`LoopbackEndpoint`,
either in process (lockstep: the world reads it right after the tick wrote it) or in
``multiprocessing.shared_memory`` under a name, so the world can run in its own
process and ``attach`` by that name. The world reads with ``ring_read`` (seqlock per
slot, never a torn sample) and outputs the safe codes whenever the driver is not armed.
"""

from __future__ import annotations

import contextlib
import secrets
from multiprocessing import resource_tracker, shared_memory

import numpy as np

from drivers.dac import ring
from drivers.dac.base import DacCapabilities, DacDriver


def attach_untracked(name: str) -> shared_memory.SharedMemory:
    # Python < 3.13 registers attached segments with the resource tracker, which then
    # unlinks them when the attaching process exits; only the creator should unlink.
    orig = resource_tracker.register
    resource_tracker.register = lambda *a, **k: None
    try:
        return shared_memory.SharedMemory(name=name)
    finally:
        resource_tracker.register = orig


class LoopbackEndpoint:
    """The ring the driver writes and the world reads, in process or in shared memory."""

    def __init__(self, buf: np.ndarray, shm: shared_memory.SharedMemory | None, owner: bool):
        self.buf = buf
        self._shm = shm
        self._owner = owner
        self.cursor = ring.new_cursor()

    @property
    def name(self) -> str | None:
        """Shared-memory name to ``attach`` to (None in process)."""
        return self._shm.name if self._shm is not None else None

    @property
    def n_channels(self) -> int:
        return int(self.buf[ring.H_NCH])

    @classmethod
    def in_process(cls, n_channels: int = 3, n_slots: int = 1024, safe_codes=None):
        """Lockstep mode: an ordinary array shared by driver and world in one process."""
        safe = [0] * n_channels if safe_codes is None else safe_codes
        return cls(ring.new_ring(n_channels, n_slots, safe), None, owner=True)

    @classmethod
    def create(
        cls, name: str | None = None, n_channels: int = 3, n_slots: int = 1024, safe_codes=None
    ) -> LoopbackEndpoint:
        """A new shared-memory endpoint (this process owns and unlinks it)."""
        name = name or f"hil_dac_{secrets.token_hex(4)}"
        nbytes = ring.ring_words(n_channels, n_slots) * 8
        shm = shared_memory.SharedMemory(name=name, create=True, size=nbytes)
        buf = np.ndarray((ring.ring_words(n_channels, n_slots),), np.int64, shm.buf)
        safe = [0] * n_channels if safe_codes is None else safe_codes
        ring.init_ring(buf, n_channels, n_slots, safe)
        return cls(buf, shm, owner=True)

    @classmethod
    def attach(cls, name: str) -> LoopbackEndpoint:
        """Open an endpoint another process created."""
        shm = attach_untracked(name)
        head = np.ndarray((ring.HDR,), np.int64, shm.buf)
        if head[ring.H_MAGIC] != ring.MAGIC or head[ring.H_VERSION] != ring.VERSION:
            del head
            shm.close()
            raise ValueError(f"shared memory {name!r} is not a formatted DAC loopback ring")
        n_words = ring.ring_words(int(head[ring.H_NCH]), int(head[ring.H_NSLOTS]))
        del head
        buf = np.ndarray((n_words,), np.int64, shm.buf)
        return cls(buf, shm, owner=False)

    def read(self, out: np.ndarray) -> int:
        """Next sample into ``out`` (see ``ring_read`` for the return codes)."""
        return int(ring.ring_read(self.buf, self.cursor, out))

    @property
    def lost(self) -> int:
        """Samples this reader missed because it fell behind."""
        return int(self.cursor[1])

    def close(self) -> None:
        """Detach (the owner also unlinks the segment). Keeps a private copy of the ring."""
        if self._shm is None:
            return
        self.buf = self.buf.copy()
        shm, self._shm = self._shm, None
        shm.close()
        if self._owner:
            with contextlib.suppress(FileNotFoundError):
                shm.unlink()

    def __enter__(self) -> LoopbackEndpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LoopbackDac(DacDriver):
    """DAC backend whose 'hardware' is a :class:`LoopbackEndpoint` read by the world."""

    name = "loopback"

    def __init__(
        self,
        capabilities: DacCapabilities | None = None,
        n_slots: int = 1024,
        endpoint: LoopbackEndpoint | None = None,
        shared: bool = False,
        shm_name: str | None = None,
        **_: object,
    ) -> None:
        self._n_slots = n_slots
        self._endpoint_arg = endpoint
        self._shared = shared
        self._shm_name = shm_name
        self.endpoint: LoopbackEndpoint | None = None
        super().__init__(capabilities, n_slots=n_slots)

    def _allocate_ring(self, n_slots: int) -> np.ndarray:
        caps = self.capabilities
        ep = self._endpoint_arg
        if ep is None:
            if self._shared:
                ep = LoopbackEndpoint.create(
                    self._shm_name, caps.channels, n_slots, caps.safe_codes
                )
            else:
                ep = LoopbackEndpoint.in_process(caps.channels, n_slots, caps.safe_codes)
        elif ep.n_channels != caps.channels:
            raise ValueError(f"endpoint has {ep.n_channels} channels, driver {caps.channels}")
        else:
            ep.buf[ring.HDR : ring.HDR + caps.channels] = caps.safe_codes
        self.endpoint = ep
        return ep.buf

    def _on_close(self) -> None:
        if self.endpoint is not None and self._endpoint_arg is None:
            self.endpoint.close()
            self.out_buf = self.endpoint.buf
