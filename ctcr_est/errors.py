"""Exceptions raised by ctcr-est.

Every error caused by bad input or a failed computation is a subclass of :class:`CtcrError`,
which itself subclasses :class:`ValueError`, so callers can catch one type. Messages name the
offending field and value.
"""

from __future__ import annotations

__all__ = [
    "ConfigNotFoundError",
    "CtcrError",
    "ConfigurationError",
    "LoadError",
    "MeasurementError",
    "SolverError",
    "DataFileError",
    "CheckpointMismatchError",
]


class CtcrError(ValueError):
    """Base class of every error raised by ctcr-est on bad input or failed computation."""


class ConfigurationError(CtcrError):
    """A robot, tube, configuration ``q``, scenario or option is invalid."""


class LoadError(CtcrError):
    """A load description (Gaussian mixture, tip force or moment) is invalid."""


class MeasurementError(CtcrError):
    """Marker data has the wrong shape, too many missing rows, or non-finite values."""


class DataFileError(CtcrError):
    """A file (robot TOML, dataset, marker recording) is missing, truncated or malformed."""


class ConfigNotFoundError(DataFileError, ConfigurationError):
    """A robot, scenario or other configuration named that is neither a file nor a shipped
    name: a data-file error for the API, a usage error (exit code 2) on the command line."""


class CheckpointMismatchError(CtcrError):
    """A checkpoint was made for another robot, marker layout or format version."""


class SolverError(CtcrError):
    """A numerical solve did not converge.

    Attributes
    ----------
    status : str
        Solver-specific status word (e.g. ``"max_iterations"``, Ipopt's return status).
    iterations : int
        Iterations (Newton steps, Ipopt iterations) spent before giving up.
    residual : float
        The final scaled residual (dimensionless), ``nan`` when none was computed.
    """

    def __init__(
        self,
        message: str,
        *,
        status: str = "failed",
        iterations: int = 0,
        residual: float = float("nan"),
    ) -> None:
        super().__init__(message)
        self.status = status
        self.iterations = iterations
        self.residual = residual
