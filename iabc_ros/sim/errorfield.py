"""Parametric systematic-error fields of the simulated laser-line sensor.

An error field is the simulator's ground truth for the sensor's systematic error as a
function of the four IABC features of a point (paper Sec. 3.2.3):

    x_s   [mm]   lateral position on the laser line,
    dsz   [mm]   d_SZ = z_L - z_s, depth measured from the virtual emission point,
    alpha [rad]  in-plane incidence angle (reverse incident vector -> normal, XZ plane),
    beta  [rad]  out-of-plane incidence angle (atan2(-n_y, n_z)).

``delta(x_s, dsz, alpha, beta) -> (dx, dz)`` returns the compensation Δ in mm with the
project convention **true point = measured point + Δ** (so the simulator reports
``measured = true - Δ(features of the true point)``).

Range errors.  The IABC target construction (Algorithm 1) intersects the laser ray
L_S -> P_S with the ideal sphere, so it can only observe error components *along the
ray*.  All fields here are therefore range errors by default: a scalar Δz_s is chosen
and Δx_s = -(x_s / d_SZ) · Δz_s, i.e. Δ is parallel to the ray direction
(x_s, 0, -d_SZ).  ``DefaultField(off_ray_scale=...)`` adds an optional component
perpendicular to the ray (inside the laser plane) for experiments; it is 0 by default.

DefaultField — the realistic default (the project's own design, not fitted to any data).
With u = x_s / 8 mm, w = (d_SZ - 80 mm) / 8 mm, A = alpha / 1.35, B = beta / 1.35 and
coefficients k_i in µm:

    Δz_s = k0                           offset
         + k1 A⁴ + k2 A³                U-shaped in alpha (dominant; k1 < 0)
         + k3 B⁴ + k4 beta              weaker U / slope in beta
         + k5 u w                       x_s × depth
         + k6 cos(π u) (1 - w/2)        bow along the laser line (linearity), depth-scaled
         + k7 u alpha + k8 beta w       x_s × alpha, beta × depth
         + k9 sin(2 alpha) cos(beta)    angle interaction
         + k10 w² + k11 u alpha beta + k12 alpha w

Nominal coefficients (seed 0): k = (12, -160, 5, -40, 8, 14, 13, 14, 12, 11, 7, 8, 7) µm.
Resulting statistics (uniform over the box x_s ∈ [-7.9, 7.9], d_SZ ∈ [71.3, 88.0],
alpha ∈ [-1.35, 1.35], beta ∈ [-1.38, 1.05]): std(Δz) ≈ 47 µm over the box, ≈ 14 µm for
|alpha|, |beta| < 0.7 rad; mean Δz ≈ +8 µm at alpha = 0, ≈ -145 … -160 µm at
|alpha| = 1.35 rad; RMS(Δx) ≈ 3 µm (range-only).  These follow the magnitudes described
for a real LJ-V7060 (tens of µm, dominated by a U-shape in alpha with interactions at small
angles, Δx a few µm; paper Fig. A2: Δz mostly within ±50 µm, Δx within ±5 µm); no measured
data is used or embedded.

``seed`` != 0 multiplies every coefficient by an independent factor in [0.7, 1.3]
(the shape stays, the field differs); ``scale`` multiplies the whole field.

LinearField — Δz_s = dz0 + dz_dx · x_s + dz_dd · (d_SZ - 80) (range error, Δx as above).
A Δz linear in x_s is almost indistinguishable from a rotation of the sensor about its Y
axis, which makes it the example for the hand-eye / error-model trade-off.

RealisticField — a second realistic field of the project's own design (issue "no harm"),
deliberately *not* polynomial, so that a polynomial error model cannot represent it exactly
and has to be judged on how it behaves off the sphere's part of the feature space. With
u = x_s / 8 mm, w = (d_SZ - 80 mm) / 8 mm, g(t) = (sec t - 1) / (sec 1.35 - 1) (0 at
normal incidence, 1 at 1.35 rad: the growth of the spot footprint with the angle) and
coefficients in µm:

    Δz_s = c0                                          offset
         + c1 g(α) + c2 tanh(α / 0.3)                  U in α (dominant, c1 < 0), asymmetric
         + c3 g(β) + c4 tanh(β / 0.4)                  weaker U / slope in β
         + c5 exp(-(α² + β²) / (2 · 0.35²)) cos(1.3 π u)   bump at normal incidence, wavy in x_s
         + c6 tanh(α / 0.2) u (1 + w / 2)              x_s × sign(α): strong at small angles
         + c7 tanh(α / 0.25) tanh(β / 0.25)            α × β at small angles
         + c8 cos(π u) (1 - 0.4 w)                     bow along the line, depth-scaled
         + c9 tanh(1.5 w) + c10 (sqrt(w² + 0.04) - 0.2)    depth nonlinearity (kinked)
         + c11 g(α) w                                  grazing × depth

and an error *perpendicular to the ray* in the laser plane (which Algorithm 1 cannot see):

    m = c12 u tanh(α / 0.5) + c13 sin(π u) + c14 u tanh(β / 0.5)

Nominal c = (15, -165, 6, -45, 5, 16, 10, 6, 9, 7, 4, -20, 3, 1, 0.8) µm: std(Δz) ≈ 40 µm
over the feature box, ≈ 15 µm for |α|, |β| < 0.7 rad; mean Δz ≈ +8 µm at α = 0 and
-150 … -162 µm at |α| = 1.35 rad; RMS(Δx) ≈ 3 µm of which ≈ 1.5 µm off the ray. Designed
from the verbal description of a real LJ-V7060's field (data/README.md), not fitted to
any table. ``seed`` and ``scale`` as for DefaultField.

NoError — Δ ≡ 0.

Every field serialises to a plain dict (``to_dict``) and back (``field_from_dict``);
the dict holds only str / float / int / list values so it can go into YAML as is.
Inputs and outputs of ``delta`` are mm and rad (the field is a function of sensor-frame
features, so its dict is unit-tagged ``mm`` regardless of the SI truth file around it).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "ErrorField",
    "NoError",
    "DefaultField",
    "LinearField",
    "RealisticField",
    "REALISTIC_COEFFICIENTS_UM",
    "field_from_dict",
    "make_field",
    "DEFAULT_COEFFICIENTS_UM",
    "FEATURE_BOX",
]

#: Nominal DefaultField coefficients k0..k12 in µm (see the module docstring).
DEFAULT_COEFFICIENTS_UM: tuple[float, ...] = (12.0, -160.0, 5.0, -40.0, 8.0, 14.0, 13.0, 14.0,
                                              12.0, 11.0, 7.0, 8.0, 7.0)

#: Nominal RealisticField coefficients c0..c14 in µm (see the module docstring).
REALISTIC_COEFFICIENTS_UM: tuple[float, ...] = (15.0, -165.0, 6.0, -45.0, 5.0, 16.0, 10.0, 6.0,
                                                9.0, 7.0, 4.0, -20.0, 3.0, 1.0, 0.8)

#: Feature box of a LJ-V7060-like sensor: (min, max) of x_s, dsz (mm), alpha, beta (rad).
FEATURE_BOX: dict[str, tuple[float, float]] = {
    "x_s": (-7.93, 7.89),
    "dsz": (71.32, 87.95),
    "alpha": (-1.35, 1.35),
    "beta": (-1.38, 1.05),
}

_UM = 1e-3  # µm -> mm


def _range_to_xz(x_s: np.ndarray, dsz: np.ndarray, dz: np.ndarray,
                 off_ray: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Δz along the ray -> (Δx, Δz); plus an optional off-ray magnitude (mm) ⟂ ray in XZ."""
    dx = -(x_s / dsz) * dz
    if off_ray is not None:
        norm = np.hypot(x_s, dsz)
        # unit vector perpendicular to the ray direction (x_s, -dsz) in the XZ plane
        dx = dx + off_ray * dsz / norm
        dz = dz + off_ray * x_s / norm
    return dx, dz


class ErrorField:
    """Base class: ``delta(x_s, dsz, alpha, beta) -> (dx, dz)`` in mm (true = measured + Δ)."""

    kind = "base"

    def delta(self, x_s, dsz, alpha, beta) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover
        raise NotImplementedError

    def __call__(self, x_s, dsz, alpha, beta) -> tuple[np.ndarray, np.ndarray]:
        return self.delta(x_s, dsz, alpha, beta)

    def to_dict(self) -> dict[str, Any]:  # pragma: no cover
        raise NotImplementedError

    @staticmethod
    def _broadcast(x_s, dsz, alpha, beta):
        return np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (x_s, dsz, alpha, beta)))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.to_dict()})"


class NoError(ErrorField):
    """Δ ≡ 0."""

    kind = "none"

    def delta(self, x_s, dsz, alpha, beta):
        x_s, _, _, _ = self._broadcast(x_s, dsz, alpha, beta)
        return np.zeros(x_s.shape), np.zeros(x_s.shape)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind}


class _CoefficientField(ErrorField):
    """A field of nominal coefficients (µm, ``nominal_um``) that a seed varies, with a range
    part and an optional off-ray part (``range_error``, ``off_ray_error``): the common part of
    :class:`DefaultField` and :class:`RealisticField`."""

    nominal_um: tuple[float, ...] = ()
    seed_salt = 0

    def __init__(self, seed: int, scale: float, off_ray_scale: float,
                 coefficients_um: list[float] | None) -> None:
        self.seed = int(seed)
        self.scale = float(scale)
        self.off_ray_scale = float(off_ray_scale)
        if coefficients_um is not None:
            k = np.asarray(coefficients_um, dtype=np.float64)
            if k.shape != (len(self.nominal_um),):
                raise ValueError(f"{type(self).__name__}: need {len(self.nominal_um)} coefficients")
        else:
            k = np.asarray(self.nominal_um, dtype=np.float64)
            if self.seed != 0:
                rng = np.random.default_rng(np.random.SeedSequence([self.seed_salt, self.seed]))
                k = k * rng.uniform(0.7, 1.3, size=k.shape)
        self.coefficients_um = k

    def range_error(self, x_s, dsz, alpha, beta) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def off_ray_error(self, x_s, dsz, alpha, beta) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def delta(self, x_s, dsz, alpha, beta):
        x_s, dsz, alpha, beta = self._broadcast(x_s, dsz, alpha, beta)
        dz = self.range_error(x_s, dsz, alpha, beta)
        off = self.off_ray_error(x_s, dsz, alpha, beta) if self.off_ray_scale != 0.0 else None
        return _range_to_xz(x_s, dsz, dz, off)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "seed": self.seed,
            "scale": self.scale,
            "off_ray_scale": self.off_ray_scale,
            "coefficients_um": [float(v) for v in self.coefficients_um],
            "units": "inputs x_s, dsz mm, alpha, beta rad; output mm; coefficients um",
        }


class DefaultField(_CoefficientField):
    """The realistic default field (module docstring).

    Args:
        seed: 0 = the nominal coefficients; any other int varies each coefficient by a
            factor drawn uniformly from [0.7, 1.3] (deterministic in the seed).
        scale: overall multiplier of the field (0 disables it).
        off_ray_scale: magnitude multiplier of an optional off-ray error component
            (perpendicular to the laser ray, in the laser plane), 0 by default.
        coefficients_um: explicit k0..k12 in µm (overrides seed; used by ``from_dict``).
    """

    kind = "default"
    nominal_um = DEFAULT_COEFFICIENTS_UM
    seed_salt = 0x1ABC

    def __init__(self, seed: int = 0, scale: float = 1.0, off_ray_scale: float = 0.0,
                 coefficients_um: list[float] | None = None) -> None:
        super().__init__(seed, scale, off_ray_scale, coefficients_um)

    def range_error(self, x_s, dsz, alpha, beta) -> np.ndarray:
        """Δz_s (mm) of the range-error part."""
        x_s, dsz, alpha, beta = self._broadcast(x_s, dsz, alpha, beta)
        k = self.coefficients_um
        u = x_s / 8.0
        w = (dsz - 80.0) / 8.0
        A = alpha / 1.35
        B = beta / 1.35
        A2 = A * A
        dz = (k[0]
              + k[1] * A2 * A2 + k[2] * A2 * A
              + k[3] * (B * B) ** 2 + k[4] * beta
              + k[5] * u * w
              + k[6] * np.cos(np.pi * u) * (1.0 - 0.5 * w)
              + k[7] * u * alpha + k[8] * beta * w
              + k[9] * np.sin(2.0 * alpha) * np.cos(beta)
              + k[10] * w * w + k[11] * u * alpha * beta + k[12] * alpha * w)
        return dz * (_UM * self.scale)

    def off_ray_error(self, x_s, dsz, alpha, beta) -> np.ndarray:
        """Signed off-ray magnitude (mm), 0 unless ``off_ray_scale`` != 0."""
        x_s, dsz, alpha, beta = self._broadcast(x_s, dsz, alpha, beta)
        u = x_s / 8.0
        w = (dsz - 80.0) / 8.0
        m = 4.0 * u * (alpha / 1.35) + 2.0 * u * w + 1.5 * np.sin(np.pi * u)
        return m * (_UM * self.scale * self.off_ray_scale)


class LinearField(ErrorField):
    """Range error Δz_s = dz0 + dz_dx · x_s + dz_dd · (d_SZ - 80 mm) (all mm, mm/mm)."""

    kind = "linear"

    def __init__(self, dz0: float = 0.0, dz_dx: float = 0.002, dz_dd: float = 0.0) -> None:
        self.dz0 = float(dz0)
        self.dz_dx = float(dz_dx)
        self.dz_dd = float(dz_dd)

    def delta(self, x_s, dsz, alpha, beta):
        x_s, dsz, _, _ = self._broadcast(x_s, dsz, alpha, beta)
        dz = self.dz0 + self.dz_dx * x_s + self.dz_dd * (dsz - 80.0)
        return _range_to_xz(x_s, dsz, dz)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "dz0_mm": self.dz0, "dz_dx": self.dz_dx, "dz_dd": self.dz_dd,
                "units": "dz0 mm; dz_dx, dz_dd mm per mm"}


class RealisticField(_CoefficientField):
    """A non-polynomial realistic field (module docstring), off-ray x error included.

    Args:
        seed: 0 = the nominal coefficients; any other int multiplies each coefficient by a
            factor drawn uniformly from [0.7, 1.3] (deterministic in the seed).
        scale: overall multiplier of the field (0 disables it).
        off_ray_scale: multiplier of the off-ray component (1 by default, 0 = range only).
        coefficients_um: explicit c0..c14 in µm (overrides seed; used by ``from_dict``).
    """

    kind = "realistic"
    nominal_um = REALISTIC_COEFFICIENTS_UM
    seed_salt = 0x2EA1

    def __init__(self, seed: int = 0, scale: float = 1.0, off_ray_scale: float = 1.0,
                 coefficients_um: list[float] | None = None) -> None:
        super().__init__(seed, scale, off_ray_scale, coefficients_um)

    @staticmethod
    def _g(t: np.ndarray) -> np.ndarray:
        # (sec t - 1) / (sec 1.35 - 1), evaluated with |t| capped below pi/2
        t = np.clip(t, -1.5, 1.5)
        return (1.0 / np.cos(t) - 1.0) / (1.0 / math.cos(1.35) - 1.0)

    def range_error(self, x_s, dsz, alpha, beta) -> np.ndarray:
        """Δz_s (mm) of the range-error part."""
        x_s, dsz, alpha, beta = self._broadcast(x_s, dsz, alpha, beta)
        c = self.coefficients_um
        u = x_s / 8.0
        w = (dsz - 80.0) / 8.0
        ga = self._g(alpha)
        dz = (c[0]
              + c[1] * ga + c[2] * np.tanh(alpha / 0.3)
              + c[3] * self._g(beta) + c[4] * np.tanh(beta / 0.4)
              + c[5] * np.exp(-(alpha * alpha + beta * beta) / (2.0 * 0.35 ** 2)) * np.cos(1.3 * np.pi * u)
              + c[6] * np.tanh(alpha / 0.2) * u * (1.0 + 0.5 * w)
              + c[7] * np.tanh(alpha / 0.25) * np.tanh(beta / 0.25)
              + c[8] * np.cos(np.pi * u) * (1.0 - 0.4 * w)
              + c[9] * np.tanh(1.5 * w) + c[10] * (np.sqrt(w * w + 0.04) - 0.2)
              + c[11] * ga * w)
        return dz * (_UM * self.scale)

    def off_ray_error(self, x_s, dsz, alpha, beta) -> np.ndarray:
        """Signed magnitude (mm) of the component perpendicular to the ray, in the laser plane."""
        x_s, dsz, alpha, beta = self._broadcast(x_s, dsz, alpha, beta)
        c = self.coefficients_um
        u = x_s / 8.0
        m = (c[12] * u * np.tanh(alpha / 0.5) + c[13] * np.sin(np.pi * u)
             + c[14] * u * np.tanh(beta / 0.5))
        return m * (_UM * self.scale * self.off_ray_scale)


def field_from_dict(d: dict[str, Any]) -> ErrorField:
    """Inverse of ``ErrorField.to_dict``."""
    if not isinstance(d, dict) or "kind" not in d:
        raise ValueError("error field: expected a dict with a 'kind' key")
    kind = d["kind"]
    if kind == "none":
        return NoError()
    if kind == "default":
        return DefaultField(seed=int(d.get("seed", 0)), scale=float(d.get("scale", 1.0)),
                            off_ray_scale=float(d.get("off_ray_scale", 0.0)),
                            coefficients_um=d.get("coefficients_um"))
    if kind == "realistic":
        return RealisticField(seed=int(d.get("seed", 0)), scale=float(d.get("scale", 1.0)),
                              off_ray_scale=float(d.get("off_ray_scale", 1.0)),
                              coefficients_um=d.get("coefficients_um"))
    if kind == "linear":
        return LinearField(dz0=float(d.get("dz0_mm", 0.0)), dz_dx=float(d.get("dz_dx", 0.002)),
                           dz_dd=float(d.get("dz_dd", 0.0)))
    raise ValueError(f"error field: unknown kind {kind!r}")


def make_field(name: str, seed: int = 0, scale: float = 1.0) -> ErrorField:
    """Field by CLI name: ``default`` | ``realistic`` | ``none`` | ``linear``."""
    if name == "none":
        return NoError()
    if name == "default":
        return DefaultField(seed=seed, scale=scale)
    if name == "realistic":
        return RealisticField(seed=seed, scale=scale)
    if name == "linear":
        return LinearField(dz_dx=0.002 * scale)
    raise ValueError(f"unknown error field {name!r} (default|realistic|none|linear)")
