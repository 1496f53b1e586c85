"""One root for every error hit-edge raises on purpose.

Foreign exceptions are wrapped with ``raise ... from exc`` so the cause is kept.
Runtime checks raise these; ``assert`` is for tests only.
"""
from __future__ import annotations


class HitEdgeError(Exception):
    """Root of all hit-edge errors."""


class ConfigError(HitEdgeError):
    """A configuration value is missing, of the wrong type or out of range."""


class DataFormatError(HitEdgeError):
    """A data file cannot be read: names the file, line (1-based), column and reason."""

    def __init__(self, path, reason: str, line: int | None = None, column: str | None = None):
        self.path = str(path)
        self.line = line
        self.column = column
        self.reason = reason
        where = self.path
        if line is not None:
            where += f", line {line}"
        if column is not None:
            where += f", column {column!r}"
        super().__init__(f"{where}: {reason}")


class DecodeError(HitEdgeError):
    """Bytes on the wire (Zenoh payload, CAN frame) do not decode."""


class TransportUnavailable(HitEdgeError):
    """A transport back-end cannot be opened (missing driver, no endpoint)."""


class ModelLoadError(HitEdgeError):
    """A model artifact is missing, corrupted (sha256 mismatch) or incompatible."""


class BudgetExceeded(HitEdgeError):
    """A latency deadline or budget was not held."""


class SimulationError(HitEdgeError):
    """SUMO failed or produced unusable output."""
