"""DAC/amplifier output drivers."""
