"""Exception classes of iabc_ros: one small class per kind of bad input or failure."""

from __future__ import annotations

__all__ = [
    "IabcError",
    "BagError",
    "CloudError",
    "SyncError",
    "CalibrationError",
    "CalibrationFileError",
    "InputUnitsError",
    "Cancelled",
    "SimulationError",
]


class IabcError(Exception):
    """Base class; the CLI prints `iabc: error: <message>` and exits non-zero."""


class BagError(IabcError):
    """A rosbag2 cannot be read or lacks what is needed (topics, types, messages)."""


class CloudError(IabcError):
    """A PointCloud2 message is malformed (fields, steps, sizes) or unsupported."""


class SyncError(IabcError):
    """Profiles and encoder samples cannot be synchronised."""


class InputUnitsError(IabcError):
    """Input data looks like the wrong units (e.g. millimetres on a metre topic)."""


class CalibrationError(IabcError):
    """The calibration cannot be computed from the data (too few points, no sphere, ...)."""


class CalibrationFileError(IabcError):
    """A calibration directory is missing, truncated, tampered with or from the future."""


class Cancelled(IabcError):
    """A long-running job was cancelled by the user."""


class SimulationError(IabcError):
    """Bad simulator or path input (a path that sees nothing, an unknown scenario, ...)."""
