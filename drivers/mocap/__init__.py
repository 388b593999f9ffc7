"""Motion-capture sources (Vicon UDP object stream, ...)."""
