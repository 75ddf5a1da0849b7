"""Algorithm 2 applied with a calibration: synchronised points → workpiece-frame points.

The one place that turns a :class:`~iabc_ros.calibration.calibfile.Calibration` and a choice
(IABC, hand-eye only, traditional; table or exact model; normals) into a call of
:func:`~iabc_ros.compensation.compensate.compensate_points`. ``iabc compensate / verify``, the
compensation node and the benchmarks all compensate through here.
"""

from __future__ import annotations

import numpy as np

from ..calibration.features import FEATURE_NAMES
from ..calibration.support import DEFAULT_SUPPORT_POLICY, SupportStats
from ..compensation.compensate import compensate_points
from ..core.types import CellPoints

__all__ = ["compensate_cell_points", "model_choice"]


def model_choice(calibration, traditional: bool = False, use_error_model: bool = True,
                 exact_model: bool = False):
    """(model, trained ranges (4, 2) or None, out-of-range policy, angle limit) that a
    compensation with this calibration uses: no model for ``traditional`` or without
    ``use_error_model``; else the tabulated model (the fast path: the model object itself is
    never loaded) unless ``exact_model`` asks for the model, or there is no table."""
    table = getattr(calibration, "model_table", None)
    has_model = calibration.model is not None or getattr(calibration, "model_loader", None) is not None
    if traditional or not use_error_model:
        model = None
    elif table is not None and has_model and not exact_model:
        model = table
    elif hasattr(calibration, "get_model"):
        model = calibration.get_model()
    else:
        model = calibration.model
    info = calibration.error_model
    ranges, policy, max_angle = None, "clip", None
    if model is not None and info is not None:
        if info.trained_ranges:
            ranges = np.array([info.trained_ranges[n] for n in FEATURE_NAMES], dtype=float)
        policy = info.policy or "clip"
        max_angle = info.max_angle
    return model, ranges, policy, max_angle


def compensate_cell_points(points: CellPoints, calibration, *, traditional: bool = False,
                           normals: str | None = None, use_error_model: bool = True,
                           exact_model: bool = False, threads: int = 1,
                           normal_options: dict | None = None, support_policy: str | None = None,
                           stats: SupportStats | None = None,
                           count_profiles: tuple[int, int] | None = None,
                           passes: int = 1) -> np.ndarray:
    """Algorithm 2 on synchronised points: (N, 3) workpiece-frame points in mm (NaN = dropped).

    ``traditional`` uses the iteration-0 hand-eye and no error model (the baseline);
    ``use_error_model=False`` keeps the final hand-eye but switches the model off.
    ``threads``: threads of the normals and the model lookup (the result does not depend on it).
    The error model is the calibration's tabulated model (``calibration.model_table``, the
    fast path) when there is one, unless ``exact_model`` asks for the model itself (a
    directory written without a table always uses the model itself).
    ``normal_options``: passed to the normal estimator (the streaming replay gives each window
    the whole scan's statistics this way, :mod:`iabc_ros.app.scanplan`).
    ``support_policy``: what points outside the model's feature support get (None = the
    calibration's, :mod:`iabc_ros.calibration.support`); ``stats``: a
    :class:`~iabc_ros.calibration.support.SupportStats` the counts of this call are added to
    (only of the profiles ``count_profiles`` [a, b) of ``points`` when given: a window's own
    profiles, not its context). ``passes``: 1 = Algorithm 2 (normals of the ideal-model
    points); 2 estimates the normals again on the points the first pass compensated
    (:func:`~iabc_ros.compensation.compensate.compensate_points`).
    """
    he = calibration.hand_eye_for(traditional)
    model, ranges, policy, max_angle = model_choice(calibration, traditional, use_error_model,
                                                    exact_model)
    info = calibration.error_model
    kw = {}
    support = getattr(calibration, "support", None)
    if model is not None and support is not None:
        kw["support"] = support
        kw["support_policy"] = support_policy or (info.support_policy if info is not None
                                                  else DEFAULT_SUPPORT_POLICY)
    if normals:
        kw["normals"] = normals
    if normal_options is not None:
        kw["normal_options"] = normal_options
    pi = points.scan.profile_index()
    if stats is not None and count_profiles is not None:
        kw["count_select"] = (pi >= count_profiles[0]) & (pi < count_profiles[1])
    res = compensate_points(points.x_s, points.z_s, points.tool_position, pi,
                            points.scan.pixel, he, model, z_l=calibration.emitter_z,
                            feature_ranges=ranges, policy=policy, max_angle=max_angle,
                            threads=threads, passes=passes, **kw)
    if stats is not None and res.support is not None:
        stats.add(res.support)
    return res.P_W
