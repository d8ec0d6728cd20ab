"""The exception hierarchy.

Bad wire input is normal and is counted, not raised: decoders raise only ``DecodeError``, which
the stage that called them catches, counts and drops. Exceptions escape only for caller bugs and
bad configuration.
"""

from __future__ import annotations

__all__ = ["ConfigError", "DecodeError", "SinkError", "SourceError", "UwbCompanionError"]


class UwbCompanionError(Exception):
    """Base of every error this package raises on purpose."""


class ConfigError(UwbCompanionError):
    """A configuration value is missing, unknown or out of range.

    The message names the file, the key, the value and what was expected.
    """


class DecodeError(UwbCompanionError, ValueError):
    """A wire payload (CAN frame, MAVLink bytes, MCAP record) cannot be decoded."""


class SourceError(UwbCompanionError):
    """An input (CAN bus, MAVLink link, recording) failed or disappeared."""


class SinkError(UwbCompanionError):
    """An output (MAVLink link, recorder) failed."""
