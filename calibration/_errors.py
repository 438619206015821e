"""The few error types trajcal raises; messages name the file, column or row and what was expected."""

from __future__ import annotations


class TrajcalError(Exception):
    """Base class for every error trajcal raises on purpose."""


class InputError(TrajcalError, ValueError):
    """An input file or value does not match its contract."""


class ConfigError(InputError):
    """The run configuration is invalid."""


class EnvironmentProblem(TrajcalError, OSError):
    """A folder trajcal must write to is missing, read-only, a file, or out of space."""


class DiskFullError(EnvironmentProblem):
    """A write failed because the disk (or quota) of its folder is full."""


class SimulationError(TrajcalError, RuntimeError):
    """A SUMO run failed, crashed or timed out."""


class EstimationError(TrajcalError, RuntimeError):
    """A numerical stage (e.g. the flow QP) failed to produce a usable solution."""
