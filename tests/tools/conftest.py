"""Fixtures of the tools' tests (Table I and the cascaded baseline it flies)."""

from __future__ import annotations

import pytest

from hil.tools.table1 import kernel_dispatches
from tests.support.configs import cascaded_config


@pytest.fixture(scope="session")
def dispatching() -> None:
    """The kernel must honour ``controller.kind`` (it dispatches in runtime_tick)."""
    assert kernel_dispatches(cascaded_config())
