"""The rotary axis geometry (core.rotary): Rodrigues' rotation against the elementary
rotations, right-handedness, the workpiece map and its inverse, the angular coverage."""

from __future__ import annotations

import numpy as np
import pytest

from iabc_ros.core.geometry import rot_x, rot_y, rot_z
from iabc_ros.core.rotary import (
    RotaryAxis,
    angular_coverage,
    axis_rotation,
    base_to_workpiece,
    rotate_vectors,
    workpiece_to_base,
)


@pytest.mark.parametrize("u,elem", [((1, 0, 0), rot_x), ((0, 1, 0), rot_y), ((0, 0, 1), rot_z)])
def test_rodrigues_is_the_elementary_rotation(u, elem):
    for th in (-2.5, -0.3, 0.0, 0.7, 3.1):
        assert np.allclose(axis_rotation(u, th), elem(th), atol=1e-15)
        assert np.allclose(axis_rotation(np.array(u) * 7.0, th), elem(th), atol=1e-15)


def test_right_handed_and_fixes_the_axis():
    # +90 deg about z takes x to y (right-handed)
    assert np.allclose(axis_rotation([0, 0, 1], np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    rng = np.random.default_rng(0)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    th = rng.uniform(-4, 4, 50)
    R = axis_rotation(u, th)
    assert R.shape == (50, 3, 3)
    assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-14)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(R @ u, u, atol=1e-14)
    # the angle between v and Rv, both projected on the plane ⟂ u, is θ (sign: about u)
    v = np.cross(u, [0.3, 1.0, 0.2])
    w = R @ v
    ang = np.arctan2(np.einsum("j,nj->n", u, np.cross(v, w)), w @ v)
    assert np.allclose(ang, np.mod(th + np.pi, 2 * np.pi) - np.pi)


def test_rotate_vectors_matches_the_matrices_and_inverts():
    rng = np.random.default_rng(1)
    u = np.array([0.01, -0.02, 1.0])
    V = rng.normal(size=(40, 3))
    th = rng.uniform(-7, 7, 40)
    R = axis_rotation(u, th)
    assert np.allclose(rotate_vectors(V, u, th), np.einsum("nij,nj->ni", R, V), atol=1e-13)
    assert np.allclose(rotate_vectors(V, u, th, inverse=True), np.einsum("nji,nj->ni", R, V),
                       atol=1e-13)
    assert np.allclose(rotate_vectors(V[0], u, th[0]), R[0] @ V[0])


def test_workpiece_map_and_inverse():
    rng = np.random.default_rng(2)
    ax = RotaryAxis("c", [0.002, -0.0015, 1.0], [20.0, 35.0, -3.0])
    P_W = rng.uniform(-50, 50, (100, 3))
    th = rng.uniform(0, 2 * np.pi, 100)
    P_B = ax.to_base(P_W, th)
    assert np.allclose(ax.to_workpiece(P_B, th), P_W, atol=1e-12)
    assert np.allclose(base_to_workpiece(P_B, th, ax.direction, ax.origin), P_W, atol=1e-12)
    # the definition: P_W = Rot(u, θ)ᵀ (P_B − a), and at θ = 0 W's axes are B's
    R = axis_rotation(ax.direction, th)
    assert np.allclose(np.einsum("nji,nj->ni", R, P_B - ax.origin), P_W, atol=1e-12)
    assert np.allclose(workpiece_to_base(P_W, 0.0, ax.direction, ax.origin), P_W + ax.origin)
    # a point on the axis never moves
    on_axis = ax.origin + 17.0 * ax.direction
    assert np.allclose(ax.to_workpiece(np.tile(on_axis, (5, 1)), np.linspace(0, 6, 5)),
                       17.0 * ax.direction, atol=1e-12)


def test_angular_coverage():
    assert angular_coverage([0.3]) == 0.0
    assert angular_coverage([1.0, 1.0]) == 0.0
    assert np.isclose(angular_coverage([0.0, 2.0944, 4.1888]), 4.1888)
    # across the wrap: 350 deg and 10 deg span 20 deg, whatever the turns in between
    assert np.isclose(angular_coverage(np.deg2rad([350.0, 10.0 + 720.0])), np.deg2rad(20.0))


def test_bad_direction():
    with pytest.raises(ValueError):
        RotaryAxis("c", [0, 0, 0], [0, 0, 0])
