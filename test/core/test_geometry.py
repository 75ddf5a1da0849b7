"""URDF rpy vs the hand-eye's XYZ Euler angles (core.geometry): the conversion is exact,
handles gimbal lock, and copying the hand-eye angles into rpy would be wrong."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from iabc_ros.core.geometry import (
    euler_xyz_to_matrix,
    matrix_to_urdf_rpy,
    rot_x,
    rot_y,
    rot_z,
    rpy_to_matrix,
)

_rng = np.random.default_rng(0)
RANDOM = [tuple(_rng.uniform(-math.pi, math.pi, 3)) for _ in range(500)]
#: hand-eyes whose URDF pitch is ±pi/2 (gimbal lock of the rpy triple)
LOCKED = [(a, s * math.pi / 2, c) for s in (1, -1) for a in (0.0, 0.3, -2.0)
          for c in (0.0, 0.7, -1.1)]


def test_conventions_are_scipys_intrinsic_and_extrinsic_xyz():
    for a, b, c in RANDOM[:100]:
        assert np.allclose(euler_xyz_to_matrix((a, b, c)),
                           Rotation.from_euler("XYZ", [a, b, c]).as_matrix(), atol=1e-12)
        assert np.allclose(rpy_to_matrix((a, b, c)),
                           Rotation.from_euler("xyz", [a, b, c]).as_matrix(), atol=1e-12)


@pytest.mark.parametrize("angles", RANDOM + LOCKED)
def test_urdf_rpy_rebuilds_the_hand_eye_rotation(angles):
    R = euler_xyz_to_matrix(angles)
    rpy = matrix_to_urdf_rpy(R)
    assert -math.pi / 2 <= rpy[1] <= math.pi / 2
    assert np.abs(rpy_to_matrix(rpy) - R).max() < 1e-12


def test_near_and_at_gimbal_lock():
    for s in (1, -1):
        for d in (1e-3, 1e-6, 1e-9, 1e-12, 0.0):
            for r, y in ((0.4, 1.0), (-2.5, -3.0), (0.0, 0.0)):
                R = rot_z(y) @ rot_y(s * (math.pi / 2 - d)) @ rot_x(r)
                rpy = matrix_to_urdf_rpy(R)
                assert np.abs(rpy_to_matrix(rpy) - R).max() < 1e-8, (s, d, r, y)
                if d == 0.0:
                    assert rpy[2] == 0.0  # only roll -+ yaw is defined: yaw := 0


def test_agrees_with_scipy_away_from_the_lock():
    for a, b, c in RANDOM:
        R = euler_xyz_to_matrix((a, b, c))
        rpy = matrix_to_urdf_rpy(R)
        if abs(abs(rpy[1]) - math.pi / 2) > 1e-3:
            assert np.allclose(rpy, Rotation.from_matrix(R).as_euler("xyz"), atol=1e-9)


def test_copying_the_xyz_angles_into_rpy_is_wrong():
    abc = (0.1, 0.2, 0.3)
    R = euler_xyz_to_matrix(abc)
    assert np.abs(rpy_to_matrix(abc) - R).max() > 0.05
    assert np.allclose(matrix_to_urdf_rpy(R), (0.156419513, 0.160027220, 0.322609691), atol=1e-9)


def test_refuses_a_non_rotation():
    with pytest.raises(ValueError):
        matrix_to_urdf_rpy(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError):
        matrix_to_urdf_rpy(2 * np.eye(3))
