"""Where the error model has data: the joint support of its training features, and what
compensation does outside it (docs/DESIGN.md §4, "no harm off the sphere").

Why joint, not per feature: on a sphere the four features are tied together — the ends of
the laser line see the sphere only at grazing angles, β follows the profile's place on the
sphere, a short path shows few depths at normal incidence — so every feature can span its
whole range (``trained_ranges``) while whole *combinations* are never seen. A plate seen
head-on at the line's ends (x_s ≈ ±7 mm, α ≈ ±0.1 rad) is such a combination. A model that
uses x_s as a stand-in for α (a polynomial trend can) then applies a grazing-angle
correction to it, and the plate comes out worse than without any model.

:class:`FeatureSupport` is an occupancy grid over a FIXED box in library units
(:data:`SUPPORT_BOX`: x_s, d_SZ in mm, α, β in rad; a feature outside it falls into the edge
cell), ``bins`` cells per axis (12: 1.4 mm × 1.45 mm × 0.23 rad × 0.23 rad, 20 736 cells).
A cell with at least ``min_count`` training points is *core*; the core is dilated by
``dilate`` cells (a cell next to data is interpolation, not extrapolation). Lookup is a
few multiply-adds and one byte per point (:meth:`FeatureSupport.contains`).

Measured (docs/NO_HARM.md; a calibration sphere, plates tilted 0 / ±0.3 / ±0.6 rad about
both sensor axes, a tilted step gauge and a 40 mm cylinder; the project's realistic field
and a real LJ-V7060 error table): grids of 8, 12 and 16 bins, ``min_count`` 10 and
``dilate`` 0 / 1 were compared with a nearest-training-point distance; 12 / 10 / 1 keeps
what the model has learnt (91 % of the cells of a 5 × 5 path are supported) and flags the
plates a short path has not seen.

Policies (:data:`SUPPORT_POLICIES`, what happens to points outside the support):

``'profile'`` (default) a laser profile whose points (those with a normal) are inside the
    support for less than ``min_fraction`` (50 %) of them is not corrected at all (the
    hand-eye-only result); every other profile gets the model everywhere
    (:func:`profile_vote`). Measured: per-point zeroing corrects part of a surface and
    leaves the rest, and a surface half corrected can be *less* flat than one not corrected
    at all (plate form ratios up to 3.7 against 1.00 for the profile vote on a short path).
    A profile is also the unit the compensation node processes, and the profiles of one
    surface usually share their support. The same holds between profiles: with 90 % a
    tilted step gauge (15 % of its points, at its edges, outside) had 229 of 300 profiles
    left uncorrected and the others corrected, and its upper face came out less flat (5.6
    µm) than with the hand-eye alone (3.7 µm) or with the model everywhere (2.1 µm); plates
    the calibration has not seen are 64-100 % outside, so 50 % still leaves them alone.
``'point'``  each point outside the support is not corrected.
``'none'``   the model everywhere (the behaviour before the support existed).

The clipping of features to the trained ranges (``error_model.policy``, 'clip' / 'zero' /
'nan') still applies first; points outside the trained ranges are outside the support.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import CalibrationError
from ..core.fsutil import atomic_write_bytes
from ..core.jit import AVAILABLE as _JIT
from ..core.jit import JIT_OPTIONS, njit

__all__ = ["SUPPORT_BOX", "SUPPORT_POLICIES", "DEFAULT_SUPPORT_POLICY", "PROFILE_MIN_FRACTION",
           "FeatureSupport", "profile_vote", "support_keep", "support_stats", "SupportStats",
           "pair_occupancy", "x_alpha_occupancy", "X_ALPHA_BINS", "X_ALPHA_HALF_WIDTH",
           "X_ALPHA_ANGLE_EXTENT", "PAIR_MIN_COUNT", "PAIR_MIN_OCCUPIED"]

#: fixed box (min, max) of x_s, d_SZ (mm), α, β (rad): the LJ-V7060's features, widened to
#: the fan at the far end of the range (x_s ±8.25 mm, d_SZ 72..88 mm)
SUPPORT_BOX = np.array([[-8.3, 8.3], [71.3, 88.7], [-1.4, 1.4], [-1.4, 1.4]])
SUPPORT_POLICIES = ("profile", "point", "none")
DEFAULT_SUPPORT_POLICY = "profile"
#: a profile keeps the model when at least this fraction of its points is supported
PROFILE_MIN_FRACTION = 0.5


#: the joint x_s × α occupancy that ``iabc coverage`` checks (:mod:`iabc_ros.quality.coverage`)
#: and that Kernel 2's region rule reads (:mod:`iabc_ros.calibration.iabc`): bins per axis
#: (0.75 mm × 0.07 rad), x_s within ±7.5 mm, α within ±0.7 rad, a bin occupied with at least
#: ``PAIR_MIN_COUNT`` points, the pair covered with ``PAIR_MIN_OCCUPIED`` of its bins occupied
X_ALPHA_BINS = 20
X_ALPHA_HALF_WIDTH = 7.5
X_ALPHA_ANGLE_EXTENT = 0.7
PAIR_MIN_COUNT = 20
PAIR_MIN_OCCUPIED = 0.8


def pair_occupancy(u: np.ndarray, v: np.ndarray, edges_u: np.ndarray, edges_v: np.ndarray,
                   min_count: int) -> tuple[np.ndarray, float]:
    """Joint occupancy of two features: ((len(edges_u) − 1, len(edges_v) − 1) counts, the
    fraction of bins holding at least ``min_count`` points). Points outside the edges are
    not counted."""
    H = np.histogram2d(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64),
                       bins=(edges_u, edges_v))[0]
    return H, float((H >= min_count).mean())


def x_alpha_occupancy(X: np.ndarray, min_count: int = PAIR_MIN_COUNT) -> float:
    """Fraction of the x_s × α bins (``X_ALPHA_*``) that features ``X`` (N, 4: x_s mm, d_SZ
    mm, α, β rad) occupy: where on the laser line the sphere was seen at which in-plane
    angle. Arcs across the line show α ≈ 0 only where the sphere's crown passes (5 × 5 arcs:
    ~45 %); sweeps along the line show it at every pixel (~90 %)."""
    X = np.asarray(X, dtype=np.float64)
    eu = np.linspace(-X_ALPHA_HALF_WIDTH, X_ALPHA_HALF_WIDTH, X_ALPHA_BINS + 1)
    ev = np.linspace(-X_ALPHA_ANGLE_EXTENT, X_ALPHA_ANGLE_EXTENT, X_ALPHA_BINS + 1)
    return pair_occupancy(X[:, 0], X[:, 2], eu, ev, min_count)[1]


@dataclass
class FeatureSupport:
    """Occupancy grid of the training features (module docstring).

    Attributes:
        lo, hi: (4,) the box, library units; counts: (b0, b1, b2, b3) int32 training points
        per cell; min_count, dilate: as built; occupied: (b0, b1, b2, b3) bool after dilation.
    """

    lo: np.ndarray
    hi: np.ndarray
    counts: np.ndarray
    min_count: int = 10
    dilate: int = 1
    occupied: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # own contiguous copies: the compiled lookup has one signature for every support
        self.lo = np.array(self.lo, dtype=np.float64).reshape(4)
        self.hi = np.array(self.hi, dtype=np.float64).reshape(4)
        self.counts = np.asarray(self.counts, dtype=np.int32)
        if self.counts.ndim != 4 or not np.all(self.hi > self.lo) or min(self.counts.shape) < 1:
            raise CalibrationError("feature support: counts must be 4-D and hi > lo")
        core = self.counts >= int(self.min_count)
        occ = core
        if int(self.dilate) > 0 and core.any():
            occ = dilate_box(core, int(self.dilate))
        self.occupied = np.ascontiguousarray(occ)
        self._flat = self.occupied.reshape(-1)
        self._n = np.asarray(self.counts.shape, dtype=np.int64)
        self._scale = self._n / (self.hi - self.lo)
        self._strides = np.array([int(np.prod(self.counts.shape[d + 1:])) for d in range(4)], np.int64)

    @classmethod
    def from_features(cls, X: np.ndarray, bins: int = 12, min_count: int = 10, dilate: int = 1,
                      box: np.ndarray | None = None) -> "FeatureSupport":
        """Occupancy of the training features ``X`` (N, 4), library units (finite rows only)."""
        X = np.asarray(X, dtype=np.float64).reshape(-1, 4)
        X = X[np.all(np.isfinite(X), axis=1)]
        b = np.broadcast_to(np.asarray(bins, dtype=np.int64), (4,))
        box = SUPPORT_BOX if box is None else np.asarray(box, dtype=np.float64).reshape(4, 2)
        lo, hi = box[:, 0], box[:, 1]
        idx = np.clip(((X - lo) * (b / (hi - lo))).astype(np.int64), 0, b - 1)
        flat = np.ravel_multi_index(tuple(idx.T), tuple(int(v) for v in b))
        counts = np.bincount(flat, minlength=int(np.prod(b))).reshape(tuple(int(v) for v in b))
        return cls(lo, hi, counts.astype(np.int32), int(min_count), int(dilate))

    def contains(self, X: np.ndarray) -> np.ndarray:
        """(N,) bool: the row's cell is supported (a non-finite row is not)."""
        X = np.asarray(X, dtype=np.float64).reshape(-1, 4)
        if _JIT:
            out = np.empty(X.shape[0], np.bool_)
            _contains_kernel(np.ascontiguousarray(X), self.lo, self._scale, self._n,
                             self._strides, self._flat, out)
            return out
        with np.errstate(invalid="ignore"):
            t = (X - self.lo) * self._scale
        ok = np.all(np.isfinite(t), axis=1)
        i = np.clip(np.where(np.isfinite(t), t, 0.0), 0, self._n - 1).astype(np.int64)
        flat = i @ self._strides
        return ok & self._flat[flat]

    @property
    def occupied_fraction(self) -> float:
        """Fraction of the box's cells that are supported (after dilation)."""
        return float(self.occupied.mean())

    def describe(self) -> dict[str, Any]:
        """JSON-able summary for calibration.yaml (the box in SI: m, rad)."""
        si = np.array([1e-3, 1e-3, 1.0, 1.0])
        return {"bins": [int(v) for v in self.counts.shape], "min_count": int(self.min_count),
                "dilate": int(self.dilate),
                "box_si": [[float(a), float(b)] for a, b in zip(self.lo * si, self.hi * si)],
                "occupied_fraction": round(self.occupied_fraction, 6),
                "core_fraction": round(float((self.counts >= self.min_count).mean()), 6),
                "training_points": int(self.counts.sum())}

    # ------------------------------------------------------------------ file
    def save(self, path: "str | Path") -> None:
        """Write an npz (library units, like the model table) atomically."""
        buf = io.BytesIO()
        np.savez_compressed(buf, format=np.array("iabc_feature_support/1"), lo=self.lo, hi=self.hi,
                            counts=self.counts, min_count=np.int64(self.min_count),
                            dilate=np.int64(self.dilate))
        atomic_write_bytes(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: "str | Path") -> "FeatureSupport":
        try:
            with np.load(Path(path), allow_pickle=False) as d:
                if str(d["format"]) != "iabc_feature_support/1":
                    raise CalibrationError(f"{path}: not a feature support file")
                return cls(d["lo"], d["hi"], d["counts"], int(d["min_count"]), int(d["dilate"]))
        except (OSError, KeyError, ValueError) as e:
            raise CalibrationError(f"{path}: unreadable feature support ({e})") from None


def dilate_box(a: np.ndarray, iterations: int = 1) -> np.ndarray:
    """Binary dilation of an n-D bool grid by the full 3 × … × 3 box, ``iterations`` times,
    cells outside the grid False: ``scipy.ndimage.binary_dilation(a, np.ones((3,) * a.ndim),
    iterations=iterations)``, as 1-D dilations along each axis in turn (the box is their
    product). Without SciPy: ``scipy.ndimage`` costs ~0.3 s of every compensation's start-up."""
    out = np.array(a, dtype=bool)
    for _ in range(int(iterations)):
        for ax in range(out.ndim):
            if out.shape[ax] < 2:
                continue
            lo = (slice(None),) * ax + (slice(None, -1),)
            hi = (slice(None),) * ax + (slice(1, None),)
            prev = out.copy()
            out[hi] |= prev[lo]
            out[lo] |= prev[hi]
    return out


@njit(**JIT_OPTIONS)
def _contains_kernel(X, lo, scale, n, strides, flat, out):  # pragma: no cover - compiled
    """The compiled :meth:`FeatureSupport.contains` (the same cells as the NumPy lines)."""
    for i in range(X.shape[0]):
        c = 0
        ok = True
        for d in range(4):
            t = (X[i, d] - lo[d]) * scale[d]
            if not np.isfinite(t):
                ok = False
                break
            k = int(t) if t > 0.0 else 0
            if k > n[d] - 1:
                k = n[d] - 1
            c += k * strides[d]
        out[i] = ok and flat[c]


def profile_vote(inside: np.ndarray, profile_index: np.ndarray | None,
                 valid: np.ndarray | None = None,
                 min_fraction: float = PROFILE_MIN_FRACTION) -> np.ndarray:
    """(N,) bool: the point's profile keeps the model.

    Args:
        inside: (N,) support flags.
        profile_index: (N,) profile of each point (any non-negative ints); None = all
            points are one profile.
        valid: (N,) points that vote (those with a normal; default all). A profile without
            any valid point keeps the model (there is nothing it would change).
        min_fraction: a profile keeps the model when at least this fraction of its valid
            points is inside.
    """
    inside = np.asarray(inside, dtype=bool).ravel()
    n = inside.shape[0]
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, dtype=bool).ravel()
    if n == 0:
        return np.zeros(0, bool)
    if profile_index is None:
        v = int(valid.sum())
        return np.full(n, v == 0 or int((inside & valid).sum()) >= min_fraction * v)
    pi = np.asarray(profile_index, dtype=np.int64).ravel()
    pi = pi - int(pi.min())
    m = int(pi.max()) + 1
    cnt = np.bincount(pi, weights=valid, minlength=m)
    ins = np.bincount(pi, weights=inside & valid, minlength=m)
    ok = ins >= min_fraction * cnt - 1e-9
    return ok[pi]


@dataclass
class SupportStats:
    """Counts of one compensation under a support policy (added up over windows).

    ``points`` with a normal, ``outside`` of them outside the support, ``uncorrected`` of
    them left without correction by the policy; ``profiles`` and ``profiles_uncorrected``
    likewise per profile (profiles with at least one point with a normal)."""

    points: int = 0
    outside: int = 0
    uncorrected: int = 0
    profiles: int = 0
    profiles_uncorrected: int = 0
    policy: str = DEFAULT_SUPPORT_POLICY

    def add(self, other: "SupportStats") -> None:
        for f in fields(self):
            if f.type in (int, "int"):
                setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))
        self.policy = other.policy

    @property
    def outside_fraction(self) -> float:
        return self.outside / self.points if self.points else 0.0

    @property
    def uncorrected_fraction(self) -> float:
        return self.uncorrected / self.points if self.points else 0.0

    def as_dict(self) -> dict:
        return {"policy": self.policy, "points": int(self.points), "outside": int(self.outside),
                "outside_fraction": round(self.outside_fraction, 6),
                "uncorrected": int(self.uncorrected),
                "uncorrected_fraction": round(self.uncorrected_fraction, 6),
                "profiles": int(self.profiles), "profiles_uncorrected": int(self.profiles_uncorrected)}

    def summary(self) -> str:
        """One line for a CLI summary / log."""
        s = (f"outside the model's support: {100 * self.outside_fraction:.1f} % of {self.points} "
             f"points; policy '{self.policy}'")
        if self.policy == "profile":
            s += f": {self.profiles_uncorrected} of {self.profiles} profiles left uncorrected"
        elif self.policy == "point":
            s += f": {self.uncorrected} points left uncorrected"
        return s


def support_keep(support: FeatureSupport, X: np.ndarray, profile_index: np.ndarray | None,
                 has_normal: np.ndarray, policy: str = DEFAULT_SUPPORT_POLICY,
                 min_fraction: float = PROFILE_MIN_FRACTION) -> tuple[np.ndarray, np.ndarray]:
    """(keep, inside): (N,) bool, the point keeps its correction under ``policy``; (N,) bool,
    the point has a normal and is inside the support.

    Args:
        X: (N, 4) features as predicted (library units).
        profile_index: (N,) profile of each point, or None (one profile).
        has_normal: (N,) points with features (the others have no correction anyway).
    """
    if policy not in SUPPORT_POLICIES:
        raise CalibrationError(f"support policy must be one of {', '.join(SUPPORT_POLICIES)}, "
                               f"got {policy!r}")
    has_normal = np.asarray(has_normal, dtype=bool).ravel()
    inside = support.contains(X) & has_normal
    if policy == "none":
        keep = np.ones(inside.shape[0], bool)
    elif policy == "point":
        keep = inside | ~has_normal
    else:
        keep = profile_vote(inside, profile_index, has_normal, min_fraction)
    return keep, inside


def support_stats(keep: np.ndarray, inside: np.ndarray, has_normal: np.ndarray,
                  profile_index: np.ndarray | None, policy: str,
                  select: np.ndarray | None = None) -> SupportStats:
    """The counts of :func:`support_keep`'s masks (over the points ``select``, default all:
    a streaming window counts only its own profiles, not its context)."""
    keep = np.asarray(keep, bool).ravel()
    inside = np.asarray(inside, bool).ravel()
    hn = np.asarray(has_normal, bool).ravel()
    if select is not None:
        keep, inside, hn = keep[select], inside[select], hn[select]
        if profile_index is not None:
            profile_index = np.asarray(profile_index).ravel()[select]
    st = SupportStats(points=int(hn.sum()), outside=int((hn & ~inside).sum()),
                      uncorrected=int((hn & ~keep).sum()), policy=policy)
    if not hn.any():
        return st
    if profile_index is None:
        st.profiles, st.profiles_uncorrected = 1, int(not bool(keep[hn].all()))
    else:
        pi = np.asarray(profile_index, dtype=np.int64).ravel()[hn]
        st.profiles = int(np.unique(pi).size)
        st.profiles_uncorrected = int(np.unique(pi[~keep[hn]]).size)
    return st
