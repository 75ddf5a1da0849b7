"""Stand-in error models with known values (smooth, multilinear) and a small sphere scan,
shared by the model-table and compiled-kernel tests."""

from __future__ import annotations


import numpy as np


RANGES = np.array([[-8.0, 8.0], [72.0, 88.0], [-1.2, 1.3], [-1.3, 1.2]])


class Smooth:
    """A smooth (non-multilinear) 'error model': dz = a smooth field, dx on the ray."""

    def predict(self, X):
        X = np.asarray(X, dtype=float)
        dz = (0.004 * np.cos(1.3 * X[:, 2]) * (1 + 0.02 * X[:, 0])
              + 0.001 * np.sin(X[:, 3]) * (X[:, 1] - 80) / 8)
        return np.column_stack([-X[:, 0] / X[:, 1] * dz, dz])


class Multilinear:
    def predict(self, X):
        X = np.asarray(X, dtype=float)
        return np.column_stack([1e-3 * X[:, 0] * X[:, 2] - 2e-4 * X[:, 1] + 3e-3 * X[:, 3] * X[:, 2],
                                5e-5 * X[:, 0] * X[:, 1] - 1e-3 * X[:, 3]])


def _scan():
    from synth_lds import HE_B, Sphere, scan

    c = np.array([0.0, 0.0, 10.7])
    s_ = np.linspace(-6, 6, 20)
    path = np.concatenate([c + np.array([off, 0, 0]) + s_[:, None] * np.array([0, 1, 0])
                           for off in (-3.0, 0.0, 3.0)]) - HE_B.translation
    return HE_B, scan(Sphere((0, 0, 0), 12.7), path, HE_B, n_pixels=150, noise=0.0015, seed=3,
                      half_width=7.5)
