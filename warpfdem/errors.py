"""Exceptions that carry a clear, user-facing message (never a bare traceback)."""


class WarpFDEMError(Exception):
    """Base class of every error warpfdem raises on purpose."""


class ConfigError(WarpFDEMError, ValueError):
    """Bad input: an unknown key, a value out of range. The message names the field."""


class MeshError(WarpFDEMError, ValueError):
    """A mesh that cannot be simulated (inverted or zero-area triangles, bad file, ...)."""


class TimeStepError(WarpFDEMError, ValueError):
    """A requested time step above the stable limit."""


class BlowUpError(WarpFDEMError, RuntimeError):
    """The explicit integration became unstable (non-finite values or runaway motion)."""

    def __init__(self, message, step=None, time=None, triangle=None, position=None):
        super().__init__(message)
        self.step = step
        self.time = time
        self.triangle = triangle
        self.position = position


class DeviceMemoryError(WarpFDEMError, MemoryError):
    """A scene that does not fit the device."""
