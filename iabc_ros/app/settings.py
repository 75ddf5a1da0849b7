"""TODO docstring."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.errors import CalibrationError


@dataclass
class CalibrationSettings:
    """What a calibration run needs besides the points (library units: mm, rad).

    The node parameters and the ``iabc calibrate`` options map one to one onto these.
    """

    sphere_radius_mm: float
    sphere_center_mm: tuple = (0.0, 0.0, 0.0)
    emitter_z_mm: float = 80.0
    preset: str = "fast"
    #: Kernel-2 search: 'auto' (the preset's default: halving), 'exhaustive', 'halving'
    search: str = "auto"
    #: Kernel-2 candidates of IABC iterations >= 2: 'auto' (the preset's default: 'finalists'
    #: for paper, 'all' for fast), 'all', 'finalists' (``iabc.IabcConfig.later_candidates``)
    later_candidates: str = "auto"
    #: at most this many finalists carried into the later iterations (None = all)
    max_carried: int | None = None
    max_points: int = 250_000
    cv_folds: int = 3
    max_iterations: int = 5
    seed: int = 0
    workers: int = 1
    dask_scheduler: str | None = None
    residual: str = "tls"
    loss: str = "linear"
    method: str = "trf"
    time_offset_s: float = 0.0
    estimate_time_offset: bool = False
    policy: str = "clip"
    max_angle: float | None = None
    #: an iteration must lower the sphere RMSE by this fraction for IABC to go on (the
    #: paper stops when the RMSE rises; gains after the first iteration are < 1 % here)
    min_improvement: float = 0.01
    #: tabulate the error model on a 4-D grid after calibration (the fast compensation
    #: path, :mod:`iabc_ros.calibration.modeltable`); None = the default grid
    tabulate: bool = True
    table_shape: tuple | None = None

    def validate(self) -> None:
        """Raise CalibrationError with a one-line reason for an impossible setting."""
        if not np.isfinite(self.sphere_radius_mm) or self.sphere_radius_mm <= 0:
            raise CalibrationError(f"sphere radius must be positive, got {self.sphere_radius_mm / 1000:g} m")
        if self.sphere_radius_mm > 500:
            raise CalibrationError(
                f"sphere radius {self.sphere_radius_mm / 1000:g} m is implausible: give metres, not millimetres")
        if self.preset not in ("fast", "paper"):
            raise CalibrationError(f"unknown preset {self.preset!r}: use fast or paper")
        from ..calibration.automl import SEARCH_MODES

        if self.search not in SEARCH_MODES:
            raise CalibrationError(f"unknown search {self.search!r}: use {', '.join(SEARCH_MODES)}")
        if self.later_candidates not in ("auto", "all", "finalists"):
            raise CalibrationError(f"unknown later_candidates {self.later_candidates!r}: use auto, all or finalists")
        if self.max_carried is not None and self.max_carried < 1:
            raise CalibrationError(f"max_carried must be at least 1, got {self.max_carried}")
        if self.max_points < 1000:
            raise CalibrationError(f"max_points must be at least 1000, got {self.max_points}")
        if self.cv_folds < 2:
            raise CalibrationError(f"cv_folds must be at least 2, got {self.cv_folds}")
        if self.max_iterations < 0:
            raise CalibrationError("max_iterations must be >= 0")
        if self.workers < 1 and self.workers != -1:
            raise CalibrationError("workers must be >= 1 (or -1 for all cores)")
        if not 1.0 <= self.emitter_z_mm <= 10_000.0:
            raise CalibrationError(f"emitter_z {self.emitter_z_mm / 1000:g} m is implausible (metres expected)")
