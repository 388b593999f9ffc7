"""Real-time executive: clocks, pacing, scheduling, timing statistics."""
