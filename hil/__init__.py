"""The HIL runtime: tick kernel, estimator, controller, safety, executive and tools."""
