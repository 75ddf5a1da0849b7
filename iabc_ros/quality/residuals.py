"""The residuals of the calibration points: the ``residuals.npz`` format and its computation.

Owns :class:`Residuals` (library units: mm, rad), the file ``residuals.npz`` of a calibration
directory (:func:`write_residuals`, :func:`load_residuals`; written atomically through
:mod:`iabc_ros.core.fsutil`) and :func:`compute_residuals`, which reproduces the sphere-fit
RMSE of ``calibration.yaml`` point by point. ``iabc calibrate`` writes the file through
:func:`write_residuals_from_points`; :mod:`iabc_ros.quality.report` plots it.

``residuals.npz`` (schema ``iabc_ros/residuals/1``; ``numpy.load(..., allow_pickle=False)``;
SI like ``calibration.yaml``; N ≤ 50 000 rows, a seeded uniform subsample without
replacement, rows in the original order)::

    schema                  ()      str   "iabc_ros/residuals/1"
    x_s_m, z_s_m            (N,)    f8    RAW measured sensor coordinates, m
    tool_position_m         (N, 3)  f8    p_T of each point, m
    residual_traditional_m  (N,)    f8    ‖P_W − c‖ − r, c = the known-radius sphere fitted to
                                          P_W (free centre, as the RMSE in calibration.yaml),
                                          iteration-0 hand-eye, raw points
    residual_final_m        (N,)    f8    the same with the final hand-eye and the error model
                                          applied (NaN where the point was not compensated)
    features                (N, 4)  f8    the Algorithm-1 features the error model was applied
                                          to: [x_s m, d_SZ m, α rad, β rad]   (optional key)
    feature_names           (4,)    str   x_s, d_sz, alpha, beta
    feature_units           (4,)    str   m, m, rad, rad
    index                   (N,)    i8    row of each point in the full calibration point set
    n_total                 ()      i8    points before subsampling
    seed                    ()      i8    subsample seed

:func:`load_residuals` returns library units (mm, rad), like ``load_calibration``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..calibration.calibfile import Calibration, load_calibration
from ..calibration.features import FEATURE_NAMES, apply_delta, sphere_features_targets
from ..calibration.fitting import fit_sphere
from ..core.errors import CalibrationFileError
from ..core.fsutil import atomic_write
from ..core.geometry import lds_to_workpiece
from ..core.types import HandEye
from .pdp import _predict

__all__ = [
    "RESIDUALS_FILE",
    "RESIDUALS_SCHEMA",
    "MAX_RESIDUAL_POINTS",
    "Residuals",
    "write_residuals",
    "load_residuals",
    "compute_residuals",
    "write_residuals_from_points",
]

RESIDUALS_FILE = "residuals.npz"
RESIDUALS_SCHEMA = "iabc_ros/residuals/1"
MAX_RESIDUAL_POINTS = 50_000


@dataclass
class Residuals:
    """The calibration points of the report (library units: mm, rad).

    Attributes:
        x_s, z_s: (N,) raw measured sensor coordinates, mm.
        tool_position: (N, 3) p_T, mm.
        residual_traditional, residual_final: (N,) sphere residuals ‖P_W − c‖ − r, mm.
        features: (N, 4) [x_s mm, d_SZ mm, α rad, β rad] or None.
        index: (N,) rows in the full point set; n_total: its size; seed: subsample seed.
    """

    x_s: np.ndarray
    z_s: np.ndarray
    tool_position: np.ndarray
    residual_traditional: np.ndarray
    residual_final: np.ndarray
    features: np.ndarray | None = None
    index: np.ndarray | None = None
    n_total: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        self.x_s = np.asarray(self.x_s, dtype=np.float64).ravel()
        n = self.x_s.shape[0]
        self.z_s = np.asarray(self.z_s, dtype=np.float64).ravel()
        self.tool_position = np.asarray(self.tool_position, dtype=np.float64).reshape(-1, 3)
        self.residual_traditional = np.asarray(self.residual_traditional, dtype=np.float64).ravel()
        self.residual_final = np.asarray(self.residual_final, dtype=np.float64).ravel()
        if self.features is not None:
            self.features = np.asarray(self.features, dtype=np.float64).reshape(-1, 4)
        if self.index is None:
            self.index = np.arange(n, dtype=np.int64)
        self.index = np.asarray(self.index, dtype=np.int64).ravel()
        self.n_total = int(n if self.n_total is None else self.n_total)
        shapes = [self.z_s.shape[0], self.tool_position.shape[0], self.residual_traditional.shape[0],
                  self.residual_final.shape[0], self.index.shape[0]]
        if self.features is not None:
            shapes.append(self.features.shape[0])
        if any(s != n for s in shapes):
            raise ValueError("Residuals: arrays disagree in length")

    @property
    def n(self) -> int:
        return int(self.x_s.shape[0])


def _subsample(n: int, max_points: int, seed: int) -> np.ndarray:
    """Sorted row indices (≤ max_points,) of a seeded uniform subsample of ``n`` rows (all when fewer)."""
    if n <= max_points:
        return np.arange(n, dtype=np.int64)
    return np.sort(np.random.default_rng(seed).choice(n, size=max_points, replace=False)).astype(np.int64)


def write_residuals(cal_dir: "str | os.PathLike", x_s: ArrayLike, z_s: ArrayLike, tool_position: ArrayLike,
                    residual_traditional: ArrayLike, residual_final: ArrayLike,
                    features: ArrayLike | None = None, *, max_points: int = MAX_RESIDUAL_POINTS,
                    seed: int = 0) -> Path:
    """Write ``cal_dir/residuals.npz`` (format in the module docstring) atomically.

    Inputs are library units (mm, rad), all N calibration points: ``x_s``, ``z_s``,
    ``residual_traditional``, ``residual_final`` (N,), ``tool_position`` (N, 3); a seeded
    uniform subsample of at most ``max_points`` rows is stored. ``features`` (N, 4) is
    optional. Returns the file's path.
    """
    x_s = np.asarray(x_s, dtype=np.float64).ravel()
    n = x_s.shape[0]
    z_s = np.asarray(z_s, dtype=np.float64).ravel()
    p = np.asarray(tool_position, dtype=np.float64).reshape(-1, 3)
    rt = np.asarray(residual_traditional, dtype=np.float64).ravel()
    rf = np.asarray(residual_final, dtype=np.float64).ravel()
    arrays = [z_s, p, rt, rf]
    F = None
    if features is not None:
        F = np.asarray(features, dtype=np.float64).reshape(-1, 4)
        arrays.append(F)
    if n == 0 or any(a.shape[0] != n for a in arrays):
        raise ValueError("write_residuals: need N > 0 points and arrays of equal length")
    idx = _subsample(n, int(max_points), int(seed))
    res = Residuals(x_s[idx], z_s[idx], p[idx], rt[idx], rf[idx], None if F is None else F[idx], idx, n,
                    int(seed))
    return _write_npz(cal_dir, res)


def _write_npz(cal_dir: "str | os.PathLike", res: Residuals) -> Path:
    """``res`` as ``cal_dir/residuals.npz`` in SI, atomically; returns the path."""
    data: dict[str, np.ndarray] = {
        "schema": np.array(RESIDUALS_SCHEMA),
        "x_s_m": res.x_s * 1e-3,
        "z_s_m": res.z_s * 1e-3,
        "tool_position_m": res.tool_position * 1e-3,
        "residual_traditional_m": res.residual_traditional * 1e-3,
        "residual_final_m": res.residual_final * 1e-3,
        "feature_names": np.array(FEATURE_NAMES),
        "feature_units": np.array(["m", "m", "rad", "rad"]),
        "index": res.index.astype(np.int64),
        "n_total": np.array(res.n_total, dtype=np.int64),
        "seed": np.array(int(res.seed), dtype=np.int64),
    }
    if res.features is not None:
        data["features"] = res.features * np.array([1e-3, 1e-3, 1.0, 1.0])
    out = Path(cal_dir) / RESIDUALS_FILE
    with atomic_write(out, "wb") as f:
        np.savez_compressed(f, **data)
    return out


def load_residuals(cal_dir: "str | os.PathLike") -> Residuals | None:
    """Read ``residuals.npz`` of a calibration directory (or the file itself).

    Returns None when there is none. Raises CalibrationFileError when it is unreadable
    or not in the documented format (never unpickles anything).
    """
    p = Path(cal_dir)
    if p.is_dir():
        p = p / RESIDUALS_FILE
    if not p.exists():
        return None
    try:
        with np.load(p, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - zip/format errors, object arrays
        raise CalibrationFileError(f"{p} is not a readable residuals file ({type(e).__name__}: {e})"
                                   .splitlines()[0]) from None
    if str(d.get("schema", "")) != RESIDUALS_SCHEMA:
        raise CalibrationFileError(f"{p}: schema {str(d.get('schema'))!r} is not {RESIDUALS_SCHEMA!r}")
    need = ("x_s_m", "z_s_m", "tool_position_m", "residual_traditional_m", "residual_final_m")
    for k in need:
        if k not in d:
            raise CalibrationFileError(f"{p}: missing array {k!r}")
        if d[k].dtype.kind != "f":
            raise CalibrationFileError(f"{p}: {k!r} must be floating point")
    F = d.get("features")
    if F is not None:
        if F.dtype.kind != "f" or F.ndim != 2 or F.shape[1] != 4:
            raise CalibrationFileError(f"{p}: 'features' must be (N, 4) floats")
        F = F * np.array([1e3, 1e3, 1.0, 1.0])
    try:
        return Residuals(d["x_s_m"] * 1e3, d["z_s_m"] * 1e3, d["tool_position_m"] * 1e3,
                         d["residual_traditional_m"] * 1e3, d["residual_final_m"] * 1e3, F,
                         d.get("index"), int(d["n_total"]) if "n_total" in d else None,
                         int(d["seed"]) if "seed" in d else 0)
    except ValueError as e:
        raise CalibrationFileError(f"{p}: {e}") from None


def _feature_hand_eye(calib: Calibration, result: Any = None) -> HandEye:
    """The hand-eye the final error model was applied with: in :func:`iabc_ros.calibration.iabc.run_iabc`
    the features of iteration k come from the best hand-eye before it, i.e. iteration k − 1."""
    if result is not None and getattr(result, "best_iteration", 0) >= 1:
        return result.iterations[result.best_iteration - 1].hand_eye
    its = sorted(calib.iterations, key=lambda r: r.iteration)
    if calib.model is not None and its and calib.rmse_final is not None:
        best = min(its, key=lambda r: abs(r.rmse - calib.rmse_final))
        prev = [r for r in its if r.iteration == best.iteration - 1]
        if prev:
            return prev[0].hand_eye
    return calib.hand_eye


def compute_residuals(calib: Calibration, x_s: ArrayLike, z_s: ArrayLike, tool_position: ArrayLike, *,
                      max_points: int = MAX_RESIDUAL_POINTS, seed: int = 0, result: Any = None) -> Residuals:
    """Residuals of the calibration points as :func:`iabc_ros.calibration.iabc.run_iabc` defines the RMSE
    in ``calibration.yaml``: distance to the known-radius sphere fitted (free centre) to
    the points in W — traditional: iteration-0 hand-eye, raw points; final: the error model
    applied to the Algorithm-1 features (computed with the hand-eye of the iteration
    before the best, ``result`` or the iteration table tell which) and the final hand-eye.

    ``x_s``, ``z_s`` (N,), ``tool_position`` (N, 3) in mm; computed on a seeded subsample
    of ``max_points`` (:class:`Residuals` out, mm).
    """
    x_s = np.asarray(x_s, dtype=np.float64).ravel()
    z_s = np.asarray(z_s, dtype=np.float64).ravel()
    p = np.asarray(tool_position, dtype=np.float64).reshape(-1, 3)
    idx = _subsample(x_s.shape[0], max_points, seed)
    x, z, q = x_s[idx], z_s[idx], p[idx]
    r = calib.sphere_radius

    def resid(he, xx, zz):
        return fit_sphere(lds_to_workpiece(xx, zz, q, he), radius=r).residuals

    rt = resid(calib.traditional, x, z)
    fs = sphere_features_targets(x, z, q, _feature_hand_eye(calib, result), radius=r, z_l=calib.emitter_z)
    X = fs.X
    if calib.model is not None:
        ok = np.all(np.isfinite(X), axis=1)
        delta = np.zeros((x.shape[0], 2))
        if ok.any():
            delta[ok] = _predict(calib.model, X[ok])
        xc, zc = apply_delta(x, z, delta)
        rf = np.full(x.shape[0], np.nan)
        rf[ok] = fit_sphere(lds_to_workpiece(xc[ok], zc[ok], q[ok], calib.hand_eye), radius=r).residuals
    else:
        rf = resid(calib.hand_eye, x, z)
    return Residuals(x, z, q, rt, rf, X, idx, x_s.shape[0], seed)


def write_residuals_from_points(cal_dir: "str | os.PathLike", points: Any, outcome: Any = None, *,
                                max_points: int = MAX_RESIDUAL_POINTS, seed: int = 0) -> Path:
    """``iabc calibrate``'s hook: :func:`compute_residuals` on the calibration points
    (anything with ``x_s``, ``z_s``, ``tool_position`` in mm, e.g. ``CellPoints``) and
    :func:`write_residuals`. ``outcome`` (``app.calibrate.CalibrationOutcome``) supplies the
    calibration and the IABC result; None = load the calibration from ``cal_dir``."""
    if outcome is not None:
        calib, result = outcome.calibration, getattr(outcome, "result", None)
    else:
        calib, result = load_calibration(cal_dir), None
    res = compute_residuals(calib, points.x_s, points.z_s, points.tool_position, max_points=max_points,
                            seed=seed, result=result)
    return _write_npz(cal_dir, res)
