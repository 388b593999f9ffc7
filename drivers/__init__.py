"""Hardware abstraction: motion-capture sources and DAC/amplifier drivers."""
