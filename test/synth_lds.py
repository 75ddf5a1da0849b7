"""Small, independent ray-casting scanner for the tests of Kernel 1, features, IABC,
normals and compensation (kept separate from ``iabc_ros.sim.scenarios`` on purpose: the tests
cross-check the library against geometry written from scratch here).

A laser fan from the virtual emission point L_S = (0, 0, z_L) is cast against a sphere,
a cylinder or a plane; the first hit is the true point; the error field (true = measured + Δ)
and Gaussian noise are applied in the sensor frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from iabc_ros.core.geometry import euler_xyz_to_matrix
from iabc_ros.core.types import HandEye


# ---------------------------------------------------------------- surfaces

class Sphere:
    def __init__(self, center=(0.0, 0.0, 0.0), radius=10.0):
        self.c = np.asarray(center, float)
        self.r = float(radius)

    def hit(self, O, D):
        oc = O - self.c
        b = np.einsum("ij,ij->i", D, oc)
        cc = np.einsum("ij,ij->i", oc, oc) - self.r ** 2
        disc = b * b - cc
        s = -b - np.sqrt(np.where(disc >= 0, disc, np.nan))
        return np.where(s > 0, s, np.nan)

    def normal(self, P):
        v = P - self.c
        return v / np.linalg.norm(v, axis=1)[:, None]

    def distance(self, P):
        return np.linalg.norm(P - self.c, axis=1) - self.r


class Cylinder:
    def __init__(self, point=(0.0, 0.0, 0.0), axis=(0.0, 1.0, 0.0), radius=5.0):
        self.p = np.asarray(point, float)
        a = np.asarray(axis, float)
        self.a = a / np.linalg.norm(a)
        self.r = float(radius)

    def _perp(self, v):
        return v - np.outer(v @ self.a, self.a)

    def hit(self, O, D):
        oc = self._perp(O - self.p)
        dp = self._perp(D)
        A = np.einsum("ij,ij->i", dp, dp)
        B = np.einsum("ij,ij->i", dp, oc)
        C = np.einsum("ij,ij->i", oc, oc) - self.r ** 2
        disc = B * B - A * C
        s = (-B - np.sqrt(np.where(disc >= 0, disc, np.nan))) / A
        return np.where(s > 0, s, np.nan)

    def normal(self, P):
        v = self._perp(P - self.p)
        return v / np.linalg.norm(v, axis=1)[:, None]

    def distance(self, P):
        return np.linalg.norm(self._perp(P - self.p), axis=1) - self.r


class Plane:
    def __init__(self, point=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0)):
        self.p = np.asarray(point, float)
        n = np.asarray(normal, float)
        self.n = n / np.linalg.norm(n)

    def hit(self, O, D):
        den = D @ self.n
        s = ((self.p - O) @ self.n) / np.where(np.abs(den) > 1e-12, den, np.nan)
        return np.where(s > 0, s, np.nan)

    def normal(self, P):
        return np.broadcast_to(self.n, P.shape).copy()

    def distance(self, P):
        return (P - self.p) @ self.n


# ---------------------------------------------------------------- scanner

@dataclass
class SynthScan:
    x_s: np.ndarray            # (N,) measured
    z_s: np.ndarray
    tool_position: np.ndarray  # (N, 3)
    profile_index: np.ndarray  # (N,)
    pixel: np.ndarray          # (N,)
    P_true_W: np.ndarray       # (N, 3)
    n_true_W: np.ndarray       # (N, 3) oriented towards the sensor
    n_true_S: np.ndarray
    features_true: np.ndarray  # (N, 4) x_s, d_SZ, alpha, beta of the TRUE point
    delta_true: np.ndarray     # (N, 2) applied Δ (true = measured + Δ)
    hand_eye: HandEye
    z_l: float

    @property
    def n(self):
        return self.x_s.shape[0]

    def subset(self, m):
        kw = {k: (v[m] if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()}
        return SynthScan(**kw)


def alpha_beta(x_s, z_s, n_S, z_l):
    """Feature angles written out independently (project definition)."""
    Ix, Iz = -x_s, z_l - z_s
    alpha = np.arctan2(Iz * n_S[:, 0] - Ix * n_S[:, 2], Ix * n_S[:, 0] + Iz * n_S[:, 2])
    beta = np.arctan2(-n_S[:, 1], n_S[:, 2])
    return alpha, beta


def scan(surface, tool_positions, hand_eye: HandEye, *, n_pixels=120, z_l=80.0, half_width=8.0,
         z_range=(-8.0, 8.0), max_incidence=1.35, field=None, noise=0.0, noise_x=0.0,
         seed=0, range_error=None):
    """Cast the fan from every tool position; returns a SynthScan of the valid points.

    field: an errorfield-like object ``delta(x_s, dsz, alpha, beta) -> (dx, dz)``.
    range_error: optional callable ``e(x_s, dsz, alpha, beta) -> (N,)`` mm moving the measured
        point along its ray by e (further from L_S for e > 0) — the exact case of Algorithm 1.
    """
    rng = np.random.default_rng(seed)
    p = np.asarray(tool_positions, float)
    P = p.shape[0]
    R = euler_xyz_to_matrix(hand_eye.angles)
    xj = np.linspace(-half_width, half_width, n_pixels)
    d_S = np.column_stack([xj, np.zeros(n_pixels), -np.full(n_pixels, z_l)])
    d_S /= np.linalg.norm(d_S, axis=1)[:, None]
    L_S = np.array([0.0, 0.0, z_l])
    O = np.repeat(p + hand_eye.translation + R @ L_S, n_pixels, axis=0)
    Dw = np.tile(d_S @ R.T, (P, 1))
    s = surface.hit(O, Dw)
    prof = np.repeat(np.arange(P), n_pixels)
    pix = np.tile(np.arange(n_pixels), P)
    ok = np.isfinite(s)
    s, O, Dw, prof, pix = s[ok], O[ok], Dw[ok], prof[ok], pix[ok]
    Pw = O + s[:, None] * Dw
    nw = surface.normal(Pw)
    nw *= np.sign(np.einsum("ij,ij->i", nw, -Dw))[:, None]
    cosi = np.einsum("ij,ij->i", nw, -Dw)
    dS = d_S[pix]
    P_S = L_S + s[:, None] * dS
    x_t, z_t = P_S[:, 0], P_S[:, 2]
    keep = (cosi > np.cos(max_incidence)) & (z_t >= z_range[0]) & (z_t <= z_range[1]) \
        & (np.abs(x_t) <= half_width * (z_l - z_t) / z_l + 1e-9)
    Pw, nw, prof, pix, x_t, z_t, s, dS = Pw[keep], nw[keep], prof[keep], pix[keep], x_t[keep], \
        z_t[keep], s[keep], dS[keep]
    nS = nw @ R
    a, b = alpha_beta(x_t, z_t, nS, z_l)
    feats = np.column_stack([x_t, z_l - z_t, a, b])
    x_m, z_m = x_t.copy(), z_t.copy()
    delta = np.zeros((x_t.size, 2))
    if field is not None:
        dx, dz = field.delta(x_t, z_l - z_t, a, b)
        delta = np.column_stack([dx, dz])
        x_m = x_m - dx
        z_m = z_m - dz
    if range_error is not None:
        e = range_error(x_t, z_l - z_t, a, b)
        x_m = x_m + e * dS[:, 0]
        z_m = z_m + e * dS[:, 2]
        delta = delta + np.column_stack([-e * dS[:, 0], -e * dS[:, 2]])
    if noise > 0:
        z_m = z_m + rng.normal(scale=noise, size=z_m.size)
    if noise_x > 0:
        x_m = x_m + rng.normal(scale=noise_x, size=x_m.size)
    return SynthScan(x_s=x_m, z_s=z_m, tool_position=p[prof], profile_index=prof, pixel=pix,
                     P_true_W=Pw, n_true_W=nw, n_true_S=nS, features_true=feats, delta_true=delta,
                     hand_eye=hand_eye, z_l=z_l)


def sphere_path(hand_eye: HandEye, *, radius=10.0, center=(0.0, 0.0, 0.0), heights=(-5, -2, 1, 4),
                offsets=(-9, -4.5, 0, 4.5, 9), n_profiles=50, both_directions=True,
                move_z=True, extent=None):
    """Tool positions of the paper-like calibration path: straight passes over the sphere at
    several depths and lateral offsets, along X and (optionally) along Y.

    ``heights`` are the depths (mm) of the sensor origin above the sphere top; with
    ``move_z=False`` every pass is at the first height (the Z axis never moves).
    """
    c = np.asarray(center, float)
    ext = (radius + 9.0) if extent is None else extent
    poses = []
    hs = heights if move_z else heights[:1]
    for h in hs:
        zc = c[2] + radius + h
        for off in offsets:
            sweep = np.linspace(-ext, ext, n_profiles)
            poses.append(np.column_stack([c[0] + sweep, np.full(n_profiles, c[1] + off),
                                          np.full(n_profiles, zc)]))
            if both_directions:
                poses.append(np.column_stack([np.full(n_profiles, c[0] + off), c[1] + sweep,
                                              np.full(n_profiles, zc)]))
    O = np.concatenate(poses)           # sensor-origin positions in W
    return O - hand_eye.translation     # tool positions p_T (S origin = p_T + t)


HE_A = HandEye([-80.34, -15.54, -61.61], [0.012, -0.021, np.pi / 2])       # c = π/2, small tilt
HE_B = HandEye([12.5, 40.0, -95.0], [np.deg2rad(3.0), np.deg2rad(-4.0), np.deg2rad(-27.0)])
HE_C = HandEye([0.3, -0.7, -120.0], [np.deg2rad(-2.0), np.deg2rad(5.0), np.deg2rad(179.0)])


def calibration_scan(hand_eye=HE_A, *, radius=10.0, center=(0.0, 0.0, 0.0), field=None, noise=0.002,
                     seed=0, n_profiles=40, n_pixels=100, range_error=None, noise_x=0.0, **path_kw):
    p = sphere_path(hand_eye, radius=radius, center=center, n_profiles=n_profiles, **path_kw)
    return scan(Sphere(center, radius), p, hand_eye, n_pixels=n_pixels, field=field,
                noise=noise, seed=seed, range_error=range_error, noise_x=noise_x)
