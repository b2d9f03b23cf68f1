"""The error synthesis raises on bad input."""


class SynthError(ValueError):
    """Bad synthesis input: missing mesh folder, unknown class, impossible configuration."""
