"""The library's error types for bad settings, shared by the modes and the sensors (no JAX)."""

__all__ = ["UnknownModeError", "ModeParameterError"]


class UnknownModeError(KeyError):
    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


class ModeParameterError(ValueError):
    """A parameter the mode does not have, or a value it refuses (a sensor the session lacks)."""
