"""Rotations and the forward model. Pure functions on arrays (mm, rad)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # types.HandEye uses these rotations; geometry needs only its interface
    from .types import HandEye

__all__ = [
    "rot_x",
    "rot_y",
    "rot_z",
    "euler_xyz_to_matrix",
    "matrix_to_euler_xyz",
    "matrix_to_quaternion_xyzw",
    "quaternion_xyzw_to_matrix",
    "lds_to_workpiece",
    "wrap_angle",
    "rpy_to_matrix",
    "matrix_to_urdf_rpy",
]


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(b: float) -> np.ndarray:
    c, s = np.cos(b), np.sin(b)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(c_: float) -> np.ndarray:
    c, s = np.cos(c_), np.sin(c_)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_xyz_to_matrix(angles: np.ndarray) -> np.ndarray:
    """(3,) (a, b, c) -> (3, 3) R = Rx(a) @ Ry(b) @ Rz(c)."""
    a, b, c = np.asarray(angles, dtype=np.float64)
    return rot_x(a) @ rot_y(b) @ rot_z(c)


def wrap_angle(x: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    x = np.asarray(x, dtype=np.float64)
    return np.pi - np.mod(np.pi - x, 2.0 * np.pi)


def matrix_to_euler_xyz(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) (a, b, c) with R = Rx(a) Ry(b) Rz(c), b in [-pi/2, pi/2]."""
    R = np.asarray(R, dtype=np.float64)
    # R[0,2] = sin(b); R[1,2] = -sin(a)cos(b); R[2,2] = cos(a)cos(b)
    # R[0,0] = cos(b)cos(c); R[0,1] = -cos(b)sin(c)
    sb = np.clip(R[0, 2], -1.0, 1.0)
    b = np.arcsin(sb)
    cb = np.cos(b)
    if cb > 1e-9:
        a = np.arctan2(-R[1, 2], R[2, 2])
        c = np.arctan2(-R[0, 1], R[0, 0])
    else:  # gimbal lock: choose c = 0
        a = np.arctan2(R[2, 1], R[1, 1])
        c = 0.0
    return wrap_angle(np.array([a, b, c]))


def matrix_to_quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (4,) unit quaternion (x, y, z, w), w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        w = 0.25 * s
        x = (R[2, 1] - R[1, 2]) / s
        y = (R[0, 2] - R[2, 0]) / s
        z = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        w = (R[2, 1] - R[1, 2]) / s
        x = 0.25 * s
        y = (R[0, 1] + R[1, 0]) / s
        z = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        w = (R[0, 2] - R[2, 0]) / s
        x = (R[0, 1] + R[1, 0]) / s
        y = 0.25 * s
        z = (R[1, 2] + R[2, 1]) / s
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        w = (R[1, 0] - R[0, 1]) / s
        x = (R[0, 2] + R[2, 0]) / s
        y = (R[1, 2] + R[2, 1]) / s
        z = 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def quaternion_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def lds_to_workpiece(x_s: np.ndarray, z_s: np.ndarray, tool_position: np.ndarray,
                     tool_T_lds: "HandEye") -> np.ndarray:
    """Ideal forward model (paper Eq. 1).

    Args:
        x_s, z_s: (N,) sensor-frame coordinates, mm.
        tool_position: (N, 3) axis readings p_T per point, mm.
        tool_T_lds: hand-eye.
    Returns:
        (N, 3) points in the workpiece frame, mm.
    """
    R = tool_T_lds.rotation
    return (np.asarray(tool_position, dtype=np.float64) + tool_T_lds.translation
            + np.outer(x_s, R[:, 0]) + np.outer(z_s, R[:, 2]))


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """(3,) URDF / tf2 (roll, pitch, yaw) -> (3, 3) R = Rz(yaw) @ Ry(pitch) @ Rx(roll).

    This is URDF's ``<origin rpy>``, tf2's ``setRPY`` and ``static_transform_publisher
    --roll --pitch --yaw``: rotations about the *fixed* parent axes x, then y, then z. It
    is not the hand-eye's intrinsic ``Rx(a) @ Ry(b) @ Rz(c)``: the same matrix has other
    angles in the two conventions (they agree only when two of the angles are 0).
    """
    r, p, y = np.asarray(rpy, dtype=np.float64)
    return rot_z(y) @ rot_y(p) @ rot_x(r)


def matrix_to_urdf_rpy(R: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """(3, 3) rotation -> (3,) URDF (roll, pitch, yaw) with ``rpy_to_matrix(rpy) == R``,
    pitch in [-pi/2, pi/2].

    For a hand-eye write ``matrix_to_urdf_rpy(euler_xyz_to_matrix((a, b, c)))`` — copying
    (a, b, c) into ``rpy`` is wrong (for (0.1, 0.2, 0.3) the matrices differ by 0.06). At
    gimbal lock (pitch = ±pi/2) only roll ∓ yaw is defined: yaw is set to 0.

    Raises:
        ValueError: ``R`` is not a rotation (orthonormal, determinant +1).
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) \
            or np.linalg.det(R) < 0:
        raise ValueError("not a rotation matrix")
    cp = float(np.hypot(R[0, 0], R[1, 0]))  # |cos(pitch)|
    pitch = float(np.arctan2(-R[2, 0], cp))
    if cp > eps:
        roll = float(np.arctan2(R[2, 1], R[2, 2]))
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    else:  # pitch = +-pi/2: R depends on roll -+ yaw only
        yaw = 0.0
        roll = float(np.arctan2(R[0, 1], R[1, 1]) if R[2, 0] < 0
                     else np.arctan2(-R[0, 1], R[1, 1]))
    return np.array([roll, pitch, yaw])
