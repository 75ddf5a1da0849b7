"""Algorithm 1: local features (x_s, d_SZ, α, β) and targets (Δx_s, Δz_s), vectorised.

Definitions (fixed project-wide; the simulator uses the same), for a measured point
P_S = (x_s, 0, z_s) with unit normal n (in S, oriented towards the sensor, n·I > 0) and the
virtual emission point L_S = (0, 0, z_L):

- reverse incident vector ``I = L_S − P_S = (−x_s, 0, z_L − z_s)``;
- ``d_SZ = z_L − z_s``;
- ``α = atan2(I_z n_x − I_x n_z, I_x n_x + I_z n_z)`` — signed angle, in the XZ plane,
  from I to the normal's XZ projection (positive from +Z_S towards +X_S, i.e. about +Y_S);
- ``β = atan2(−n_y, n_z)`` — from I's YZ direction (+Z_S) to the normal's YZ projection
  (positive about +X_S).

Targets during calibration: the sphere (known radius r) is fitted in W, its centre brought
into S per point (``C_S = Rᵀ(c − p_T − t)``), the normal is ``(P_S − C_S)/‖·‖`` and
``Q_S`` is the first intersection (seen from L_S, i.e. the visible one — the one a laser
ray physically hits; DESIGN §1 "nearest intersection") of the line L_S → P_S with the
sphere (C_S, r); ``Δ = Q_S − P_S`` (true = measured + Δ). Points whose line misses the
sphere, or whose sphere normal faces away from the sensor, are marked invalid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.errors import CalibrationError
from ..core.parallel import single_thread_blas
from ..core.types import HandEye
from .fitting import fit_sphere

__all__ = [
    "FEATURE_NAMES",
    "TARGET_NAMES",
    "FEATURES",
    "FEATURE_NAMES",
    "FEATURE_UNITS",
    "FEATURE_LABELS",
    "TARGETS",
    "TARGET_NAMES",
    "FeatureSet",
    "sphere_features_targets",
    "features_from_normals",
    "apply_delta",
    "feature_ranges",
]

#: The one feature schema: the columns of X (Algorithm 1), in order, with their library
#: units and the labels of plots. Every module that names features takes them from here.
FEATURES: tuple[tuple[str, str], ...] = (("x_s", "mm"), ("d_sz", "mm"), ("alpha", "rad"),
                                         ("beta", "rad"))
FEATURE_NAMES: tuple[str, ...] = tuple(n for n, _ in FEATURES)
FEATURE_UNITS: tuple[str, ...] = tuple(u for _, u in FEATURES)
FEATURE_LABELS: tuple[str, ...] = ("x_s", "d_SZ", "α", "β")
#: The columns of Y (the compensation Δ, true = measured + Δ), mm.
TARGETS: tuple[tuple[str, str], ...] = (("dx_s", "mm"), ("dz_s", "mm"))
TARGET_NAMES: tuple[str, ...] = tuple(n for n, _ in TARGETS)


@dataclass
class FeatureSet:
    """Features and targets of sphere points.

    Attributes:
        X: (N, 4) [x_s mm, d_SZ mm, α rad, β rad] (finite for every point).
        Y: (N, 2) [Δx_s, Δz_s] mm (NaN where invalid).
        valid: (N,) bool — the ray meets the ideal sphere and the normal faces the sensor.
        center_W: (3,) sphere centre used, mm.
        normals_S: (N, 3) unit sphere normals in S (towards the sensor).
        fit_rmse: RMSE of the known-radius sphere fit, mm (nan when the centre was given).
    """

    X: np.ndarray
    Y: np.ndarray
    valid: np.ndarray
    center_W: np.ndarray
    normals_S: np.ndarray
    fit_rmse: float = float("nan")

    @property
    def n_valid(self) -> int:
        return int(self.valid.sum())


def features_from_normals(x_s: np.ndarray, z_s: np.ndarray, n_S: np.ndarray, z_l: float = 80.0
                          ) -> np.ndarray:
    """Features (N, 4) = [x_s, d_SZ, α, β] from unit normals in S.

    Normals facing away from the sensor (n·I < 0) are flipped first, so either orientation
    may be passed. Non-finite normals give NaN angles.
    """
    x_s = np.asarray(x_s, dtype=np.float64).ravel()
    z_s = np.asarray(z_s, dtype=np.float64).ravel()
    n = np.asarray(n_S, dtype=np.float64).reshape(-1, 3)
    Ix = -x_s
    Iz = z_l - z_s
    nx, ny, nz = n[:, 0], n[:, 1], n[:, 2]
    dot = Ix * nx + Iz * nz
    sgn = np.where(dot < 0, -1.0, 1.0)
    nx, ny, nz, dot = nx * sgn, ny * sgn, nz * sgn, dot * sgn
    X = np.empty((x_s.shape[0], 4))
    X[:, 0] = x_s
    X[:, 1] = Iz
    X[:, 2] = np.arctan2(Iz * nx - Ix * nz, dot)
    X[:, 3] = np.arctan2(-ny, nz)
    return X


def apply_delta(x_s: np.ndarray, z_s: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Compensated sensor coordinates ``(x_s + Δx_s, z_s + Δz_s)``."""
    d = np.asarray(delta, dtype=np.float64).reshape(-1, 2)
    return np.asarray(x_s, dtype=np.float64) + d[:, 0], np.asarray(z_s, dtype=np.float64) + d[:, 1]


def feature_ranges(X: np.ndarray) -> np.ndarray:
    """(4, 2) per-feature [min, max] over the finite rows of X (the trained range)."""
    X = np.asarray(X, dtype=np.float64)
    ok = np.all(np.isfinite(X), axis=1)
    if not np.any(ok):
        return np.full((X.shape[1], 2), np.nan)
    return np.column_stack([X[ok].min(axis=0), X[ok].max(axis=0)])


@single_thread_blas
def sphere_features_targets(x_s: np.ndarray, z_s: np.ndarray, tool_position: np.ndarray,
                            hand_eye: HandEye, *, radius: float, z_l: float = 80.0,
                            center: np.ndarray | None = None) -> FeatureSet:
    """Algorithm 1 on sphere scans.

    Args:
        x_s, z_s: (N,) RAW measured sensor coordinates, mm.
        tool_position: (N, 3) p_T per point, mm.
        hand_eye: the current hand-eye (treated as ideal in this iteration).
        radius: sphere radius, mm (known).
        z_l: z of the virtual emission point in S, mm.
        center: sphere centre in W; None → fitted with the known radius (the paper's step).
    Returns:
        :class:`FeatureSet`.
    """
    x_s = np.asarray(x_s, dtype=np.float64).ravel()
    z_s = np.asarray(z_s, dtype=np.float64).ravel()
    p = np.asarray(tool_position, dtype=np.float64).reshape(-1, 3)
    n = x_s.shape[0]
    if z_s.shape[0] != n or p.shape[0] != n:
        raise CalibrationError("features: x_s, z_s and tool_position differ in length")
    if n == 0:
        raise CalibrationError("features: no points")
    R = hand_eye.rotation
    t = hand_eye.translation
    # P_W from the ideal model (structure of arrays)
    base = p + t                       # S origin in W per point
    P_W = base + np.outer(x_s, R[:, 0]) + np.outer(z_s, R[:, 2])
    fit_rmse = float("nan")
    if center is None:
        fit = fit_sphere(P_W, radius=radius)
        c = fit.center
        fit_rmse = fit.rmse
    else:
        c = np.asarray(center, dtype=np.float64).reshape(3)
    # centre in S per point: C_S = Rᵀ (c − p_T − t); only its x, y, z components are needed
    C_S = (c - base) @ R                # (N, 3)
    cx, cy, cz = C_S[:, 0], C_S[:, 1], C_S[:, 2]
    # sphere normal at P_S (outward = towards the sensor for a visible point)
    vx, vy, vz = x_s - cx, -cy, z_s - cz
    nv = np.sqrt(vx * vx + vy * vy + vz * vz)
    nv = np.where(nv > 0, nv, np.nan)
    nS = np.column_stack([vx / nv, vy / nv, vz / nv])
    # line L_S + s·d, d = unit(P_S − L_S), with the sphere (C_S, r): s² + 2 s d·(L−C) + ‖L−C‖² − r² = 0
    dx_, dz_ = x_s, z_s - z_l
    dl = np.sqrt(dx_ * dx_ + dz_ * dz_)
    ux, uz = dx_ / dl, dz_ / dl
    lcx, lcy, lcz = -cx, -cy, z_l - cz   # L − C
    b = ux * lcx + uz * lcz
    cc = lcx * lcx + lcy * lcy + lcz * lcz - radius * radius
    disc = b * b - cc
    hit = disc >= 0
    s = -b - np.sqrt(np.where(hit, disc, 0.0))     # first (visible) intersection
    qx = s * ux
    qz = z_l + s * uz
    Y = np.column_stack([qx - x_s, qz - z_s])
    X = features_from_normals(x_s, z_s, nS, z_l)
    faces = (-x_s) * nS[:, 0] + (z_l - z_s) * nS[:, 2] > 0
    valid = hit & (s > 0) & faces & np.all(np.isfinite(Y), axis=1) & np.all(np.isfinite(X), axis=1)
    Y[~valid] = np.nan
    return FeatureSet(X=X, Y=Y, valid=valid, center_W=c, normals_S=nS, fit_rmse=fit_rmse)
