"""The rotary workpiece axis: rotations about an axis and the turning workpiece frame W.

Contract (DESIGN, "Rotary workpiece axis"): the linear axes give a point P_B in the base frame
B; the workpiece frame W turns with the table, ``P_W = Rot(u, θ)ᵀ (P_B − a)``, where u is the
axis direction in B (unit), a the origin of W (the foot on the axis of the calibration
sphere's centre) and θ the rotary joint's position, right-handed about u. At θ = 0 W's axes
are B's. Pure functions on arrays; lengths mm (any unit, as long as a and P agree), angles rad.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["RotaryAxis", "unit_vector", "axis_rotation", "base_to_workpiece",
           "workpiece_to_base", "rotate_vectors", "angular_coverage"]


def unit_vector(v: np.ndarray) -> np.ndarray:
    """(3,) ``v / |v|``; ValueError for a zero or non-finite vector."""
    a = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(a))
    if not np.isfinite(n) or n == 0.0:
        raise ValueError(f"axis direction must be a finite non-zero vector, got {a.tolist()}")
    return a / n


def axis_rotation(u: np.ndarray, theta) -> np.ndarray:
    """Rodrigues: the rotation by θ about the unit axis u, right-handed.

    Args:
        u: (3,) axis direction (normalised here).
        theta: scalar or (N,) angles, rad.
    Returns:
        (3, 3) for a scalar θ, else (N, 3, 3): ``R = I + sin θ K + (1 − cos θ) K²`` with
        K the cross-product matrix of u (``K v = u × v``).
    """
    u = unit_vector(u)
    th = np.asarray(theta, dtype=np.float64)
    K = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    K2 = K @ K
    s = np.sin(th)[..., None, None]
    c1 = (1.0 - np.cos(th))[..., None, None]
    return np.eye(3) + s * K + c1 * K2


def rotate_vectors(v: np.ndarray, u: np.ndarray, theta, inverse: bool = False) -> np.ndarray:
    """Rotate vectors by Rot(u, θ) (``inverse``: by Rot(u, θ)ᵀ), per row.

    Args:
        v: (N, 3) vectors (or (3,)).
        u: (3,) axis direction.
        theta: scalar or (N,) angles, rad (one per row of v).
    Returns:
        (N, 3) (or (3,)) rotated vectors; Rodrigues' formula
        ``v cos θ + (u × v) sin θ + u (u · v)(1 − cos θ)``, no matrices built.
    """
    u = unit_vector(u)
    v = np.asarray(v, dtype=np.float64)
    one = v.ndim == 1
    V = v.reshape(-1, 3)
    th = np.broadcast_to(np.asarray(theta, dtype=np.float64), (V.shape[0],))
    if inverse:
        th = -th
    c = np.cos(th)[:, None]
    s = np.sin(th)[:, None]
    out = V * c + np.cross(u, V) * s + np.outer(V @ u, u) * (1.0 - c)
    return out[0] if one else out


def base_to_workpiece(P_B: np.ndarray, theta, u: np.ndarray, a: np.ndarray) -> np.ndarray:
    """P_W = Rot(u, θ)ᵀ (P_B − a).

    Args:
        P_B: (N, 3) points in the base frame (or (3,)).
        theta: scalar or (N,) table angles at each point's profile, rad.
        u: (3,) axis direction in B; a: (3,) W's origin in B (same unit as P_B).
    Returns:
        (N, 3) (or (3,)) points in the turning workpiece frame W.
    """
    d = np.asarray(P_B, dtype=np.float64) - np.asarray(a, dtype=np.float64).reshape(3)
    return rotate_vectors(d, u, theta, inverse=True)


def workpiece_to_base(P_W: np.ndarray, theta, u: np.ndarray, a: np.ndarray) -> np.ndarray:
    """P_B = a + Rot(u, θ) P_W, the inverse of :func:`base_to_workpiece` (shapes alike)."""
    return rotate_vectors(P_W, u, theta) + np.asarray(a, dtype=np.float64).reshape(3)


def angular_coverage(theta: np.ndarray) -> float:
    """The arc of the turn (rad, in [0, 2π)) that a set of table angles spans: 2π minus the
    largest gap between the angles around the circle (0 for one angle or all equal)."""
    t = np.sort(np.mod(np.asarray(theta, dtype=np.float64).ravel(), 2.0 * np.pi))
    if t.size < 2:
        return 0.0
    gaps = np.diff(np.concatenate([t, [t[0] + 2.0 * np.pi]]))
    return float(max(2.0 * np.pi - gaps.max(), 0.0))


@dataclass
class RotaryAxis:
    """A calibrated rotary workpiece axis (library units: mm, rad).

    Attributes:
        joint: the rotary joint's name in the JointState.
        direction: (3,) unit u in B.
        origin: (3,) a, W's origin in B, mm.
        std_direction: (3,) standard errors of u's components (rad), or None.
        std_origin: (3,) standard errors of a, mm, or None.
        info: further JSON-able facts of the fit (residual, ...), free-form.
    """

    joint: str
    direction: np.ndarray
    origin: np.ndarray
    std_direction: "np.ndarray | None" = None
    std_origin: "np.ndarray | None" = None
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.direction = unit_vector(self.direction)
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(3)

    def to_workpiece(self, P_B: np.ndarray, theta) -> np.ndarray:
        """(N, 3) P_W of (N, 3) P_B at the (N,) table angles θ (see the module docstring)."""
        return base_to_workpiece(P_B, theta, self.direction, self.origin)

    def to_base(self, P_W: np.ndarray, theta) -> np.ndarray:
        """(N, 3) P_B of (N, 3) P_W at the (N,) table angles θ."""
        return workpiece_to_base(P_W, theta, self.direction, self.origin)

    def rotation(self, theta) -> np.ndarray:
        """Rot(u, θ): (3, 3), or (N, 3, 3) for (N,) angles; the TF rotation base → workpiece."""
        return axis_rotation(self.direction, theta)
