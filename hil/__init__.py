"""The HIL runtime: tick kernel, estimator, controller, safety, executive and tools."""

from hil.core.jit_cache import configure as _configure_jit_cache

_configure_jit_cache()
