"""The ``null`` DAC backend: accepts and counts writes, outputs nothing (dry runs).

Nobody drains its ring; the compiled ``dac_write`` just overwrites old slots, and
``write_count`` (``out_buf[H_WSEQ]``) counts every published sample.
"""

from __future__ import annotations

from drivers.dac.base import DacCapabilities, DacDriver


class NullDac(DacDriver):
    """A DAC that goes nowhere; the full lifecycle and write path, for dry runs."""

    name = "null"

    def __init__(
        self, capabilities: DacCapabilities | None = None, n_slots: int = 64, **_: object
    ) -> None:
        super().__init__(capabilities, n_slots=n_slots)
