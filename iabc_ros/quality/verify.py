"""Verification against reference artifacts (paper Tables 6-8): geometric fits, deviations.

Every fit minimises orthogonal distances (not algebraic residuals). Points that do not
belong to the artifact's measured surface (edges, vertical faces, spikes, the fixture)
are cropped in two stages: an optional axis-aligned bounding box, then iterative trimming
by distance to the fitted geometry (``trim_sigma`` robust sigmas, MAD based), refitting
after every trim. The trimmed fraction is reported so that nothing is hidden.

Lengths are mm; results carry both the size and the form RMSE.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.optimize import least_squares

from ..core.errors import IabcError

__all__ = [
    "ArtifactSpec",
    "ArtifactResult",
    "VerificationError",
    "parse_artifact",
    "fit_sphere_free",
    "fit_cylinder",
    "fit_step",
    "verify_points",
    "crop_box",
    "fit_plane",
    "verify_plane",
]


class VerificationError(IabcError):
    """The artifact cannot be fitted (too few points, wrong artifact, no second plane)."""


@dataclass(frozen=True)
class ArtifactSpec:
    """A reference artifact: kind in {'sphere', 'cylinder', 'step', 'plane'}; nominal size, mm.

    sphere: radius; cylinder: diameter; step: height between the two planes; plane: a flat
    plate (nominal 0; ``plane_point`` (3,) mm + ``plane_normal`` (3,) = the true plane its
    offset is measured against, optional: without them only the form is measured).
    """

    kind: str
    nominal_mm: float
    plane_point: tuple | None = None
    plane_normal: tuple | None = None

    @property
    def label(self) -> str:
        if self.kind == "plane":
            return "plane"
        name = {"sphere": "radius", "cylinder": "diameter", "step": "height"}[self.kind]
        return f"{self.kind} {name} {self.nominal_mm:.4f} mm"


@dataclass
class ArtifactResult:
    """Outcome of one fit: size, deviation from nominal, form RMSE, points used."""

    kind: str
    nominal_mm: float
    size_mm: float
    deviation_mm: float
    rmse_mm: float
    n_points: int
    n_used: int
    details: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def parse_artifact(text: str, plane_m=None) -> ArtifactSpec:
    """Parse ``sphere:R``, ``cylinder:D``, ``step:H`` (sizes in metres, CLI units) or ``plane``
    (``plane_m``: the true plane as 6 numbers, a point (m) and a normal, or None)."""
    if text.strip().lower() in ("plane", "plate"):
        if plane_m is None:
            return ArtifactSpec("plane", 0.0)
        v = np.asarray(plane_m, dtype=np.float64).reshape(-1)
        if v.shape != (6,) or not np.all(np.isfinite(v)) or np.linalg.norm(v[3:]) == 0:
            raise VerificationError("the true plane is a point (x, y, z m) and a normal (nx, ny, nz)")
        if np.max(np.abs(v[:3])) > 100.0:
            raise VerificationError("the plane's point looks like millimetres; give metres")
        return ArtifactSpec("plane", 0.0, tuple(v[:3] * 1000.0), tuple(v[3:] / np.linalg.norm(v[3:])))
    try:
        kind, value = text.split(":", 1)
        size_m = float(value)
    except ValueError:
        raise VerificationError(
            f"bad artifact {text!r}: use sphere:R, cylinder:D, step:H with metres (e.g. "
            "sphere:0.0127075) or plane"
        ) from None
    kind = kind.strip().lower()
    if kind in ("pin", "pin_gauge", "cyl"):
        kind = "cylinder"
    if kind not in ("sphere", "cylinder", "step"):
        raise VerificationError(f"unknown artifact kind {kind!r}: use sphere, cylinder, step or plane")
    if not np.isfinite(size_m) or size_m <= 0:
        raise VerificationError(f"artifact size must be a positive length in metres, got {value}")
    if size_m > 1.0:
        raise VerificationError(
            f"artifact size {size_m} looks like millimetres; the command line takes metres (e.g. {size_m / 1000:g})"
        )
    return ArtifactSpec(kind, size_m * 1000.0)


def crop_box(points: np.ndarray, box_min=None, box_max=None) -> np.ndarray:
    """(N,) bool mask of points inside the axis-aligned box (mm); None = unbounded."""
    keep = np.all(np.isfinite(points), axis=1)
    if box_min is not None:
        keep &= np.all(points >= np.asarray(box_min), axis=1)
    if box_max is not None:
        keep &= np.all(points <= np.asarray(box_max), axis=1)
    return keep


def _robust_sigma(r: np.ndarray) -> float:
    med = np.median(r)
    return float(1.4826 * np.median(np.abs(r - med))) + 1e-12


def _trimmed(fit_fn, points: np.ndarray, trim_sigma: float, max_rounds: int = 6):
    """Fit, trim points beyond trim_sigma robust sigmas, refit until the set is stable."""
    keep = np.ones(len(points), dtype=bool)
    params, res = fit_fn(points[keep], None)
    for _ in range(max_rounds):
        r_all = fit_fn.residuals(params, points)
        sig = _robust_sigma(r_all[keep])
        new_keep = np.abs(r_all - np.median(r_all[keep])) <= trim_sigma * sig
        if new_keep.sum() < 20:
            break
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
        params, res = fit_fn(points[keep], params)
    return params, keep


# ---------------------------------------------------------------- sphere (free radius)
class _SphereFit:
    @staticmethod
    def residuals(p, pts):
        return np.linalg.norm(pts - p[:3], axis=1) - p[3]

    def __call__(self, pts, p0):
        if p0 is None:
            A = np.c_[2 * pts, np.ones(len(pts))]
            f = np.sum(pts**2, axis=1)
            sol, *_ = np.linalg.lstsq(A, f, rcond=None)
            c = sol[:3]
            p0 = np.r_[c, np.sqrt(max(sol[3] + c @ c, 1e-12))]

        def jac(p, pts):
            d = pts - p[:3]
            n = np.linalg.norm(d, axis=1)[:, None]
            return np.c_[-d / n, -np.ones(len(pts))]

        r = least_squares(self.residuals, p0, jac=jac, args=(pts,), method="lm")
        return r.x, r


def fit_sphere_free(points: np.ndarray, trim_sigma: float = 4.0):
    """Orthogonal-distance sphere fit with free radius. Returns (center (3,), radius, keep mask)."""
    f = _SphereFit()
    p, keep = _trimmed(f, points, trim_sigma)
    return p[:3], float(p[3]), keep


# ---------------------------------------------------------------- cylinder
def _perp_basis(d: np.ndarray):
    d = d / np.linalg.norm(d)
    a = np.array([1.0, 0, 0]) if abs(d[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(d, a)
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    return u, v


def _circle_fit_2d(xy: np.ndarray):
    A = np.c_[2 * xy, np.ones(len(xy))]
    f = np.sum(xy**2, axis=1)
    sol, *_ = np.linalg.lstsq(A, f, rcond=None)
    c = sol[:2]
    r = np.sqrt(max(sol[2] + c @ c, 1e-12))
    res = np.linalg.norm(xy - c, axis=1) - r
    return c, r, float(np.sqrt(np.mean(res**2)))


def _dir_from_angles(th, ph):
    return np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


class _CylinderFit:
    """Params: theta, phi (axis direction), point on the axis (3), radius."""

    @staticmethod
    def residuals(p, pts):
        d = _dir_from_angles(p[0], p[1])
        w = pts - p[2:5]
        perp = w - np.outer(w @ d, d)
        return np.linalg.norm(perp, axis=1) - p[5]

    def __call__(self, pts, p0):
        if p0 is None:
            p0 = self._initial(pts)
        r = least_squares(self.residuals, p0, args=(pts,), method="lm", x_scale="jac")
        return r.x, r

    def _initial(self, pts):
        rng = np.random.default_rng(0)
        sub = pts[rng.choice(len(pts), size=min(len(pts), 3000), replace=False)]
        centroid = sub.mean(axis=0)
        best = None
        # coarse search over axis directions on the upper hemisphere
        for th in np.linspace(0.0, np.pi / 2, 19):
            for ph in np.linspace(0.0, np.pi, 1 if th == 0 else 36, endpoint=False):
                d = _dir_from_angles(th, ph)
                u, v = _perp_basis(d)
                w = sub - centroid
                xy = np.c_[w @ u, w @ v]
                c, r, rms = _circle_fit_2d(xy)
                if best is None or rms < best[0]:
                    best = (rms, th, ph, centroid + c[0] * u + c[1] * v, r)
        _, th, ph, p_axis, r = best
        return np.r_[th, ph, p_axis, r]


def fit_cylinder(points: np.ndarray, trim_sigma: float = 4.0):
    """Orthogonal-distance cylinder fit. Returns (axis point, axis direction, radius, keep)."""
    f = _CylinderFit()
    p, keep = _trimmed(f, points, trim_sigma)
    return p[2:5], _dir_from_angles(p[0], p[1]), float(abs(p[5])), keep


# ---------------------------------------------------------------- step gauge (two parallel planes)
def _plane_normal_from_largest(points: np.ndarray, tol: float):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    model, inliers = pcd.segment_plane(distance_threshold=tol, ransac_n=3, num_iterations=2000,
                                       probability=0.99999)
    n = np.asarray(model[:3], dtype=float)
    n /= np.linalg.norm(n)
    mask = np.zeros(len(points), dtype=bool)
    mask[np.asarray(inliers, dtype=int)] = True
    return n, -model[3] / np.linalg.norm(model[:3]), mask


def fit_step(points: np.ndarray, nominal_height: float, trim_sigma: float = 4.0, tol: float = 0.05):
    """Fit two parallel planes (common normal, two offsets) by orthogonal distances.

    The first plane is the largest RANSAC plane (Open3D ``segment_plane``, as the paper's
    toolchain); the second is the largest plane among the remaining points that is parallel
    (within 2 deg) and offset by roughly the nominal height (30 %..170 %). Then a joint
    least-squares fit of (normal, d1, d2) with trimming on each plane.

    Returns (normal (3,), d1, d2, mask1, mask2, rmse1, rmse2) with ``n·p = d``.
    """
    if len(points) < 200:
        raise VerificationError(f"step gauge: only {len(points)} points")
    n1, d1, m1 = _plane_normal_from_largest(points, tol)
    rest = np.flatnonzero(~m1)
    found = None
    for _ in range(4):
        if len(rest) < 100:
            break
        n2, d2, m2r = _plane_normal_from_largest(points[rest], tol)
        if abs(n2 @ n1) > np.cos(np.radians(2.0)):
            if n2 @ n1 < 0:
                n2, d2 = -n2, -d2
            gap = abs(d2 - d1)
            if 0.3 * nominal_height <= gap <= 1.7 * nominal_height:
                m2 = np.zeros(len(points), dtype=bool)
                m2[rest[m2r]] = True
                found = m2
                break
        rest = rest[~m2r]
    if found is None:
        raise VerificationError(
            "step gauge: found no second plane parallel to the first at about the nominal height"
        )
    m2 = found

    def unpack(p):
        n = _dir_from_angles(p[0], p[1])
        return n, p[2], p[3]

    def resid(p, a, b):
        n, da, db = unpack(p)
        return np.r_[a @ n - da, b @ n - db]

    # orient n1 so that its polar angle parametrisation is well inside the domain
    if n1[2] < 0:
        n1, d1 = -n1, -d1
    th0 = np.arccos(np.clip(n1[2], -1, 1))
    ph0 = np.arctan2(n1[1], n1[0])
    # candidate sets: a generous band around each RANSAC plane; trimming does the rest
    band = max(6.0 * tol, 0.3)
    d1m, d2m = np.median(points[m1] @ n1), np.median(points[m2] @ n1)
    m1 = np.abs(points @ n1 - d1m) <= band
    m2 = np.abs(points @ n1 - d2m) <= band
    p = np.r_[th0, ph0, np.mean(points[m1] @ n1), np.mean(points[m2] @ n1)]
    k1, k2 = m1.copy(), m2.copy()
    for _ in range(6):
        sol = least_squares(resid, p, args=(points[k1], points[k2]), method="lm")
        p = sol.x
        n, da, db = unpack(p)
        r1 = points @ n - da
        r2 = points @ n - db
        s1 = _robust_sigma(r1[k1])
        s2 = _robust_sigma(r2[k2])
        nk1 = m1 & (np.abs(r1) <= trim_sigma * s1)
        nk2 = m2 & (np.abs(r2) <= trim_sigma * s2)
        if np.array_equal(nk1, k1) and np.array_equal(nk2, k2):
            break
        k1, k2 = nk1, nk2
    n, da, db = unpack(p)
    rm1 = float(np.sqrt(np.mean((points[k1] @ n - da) ** 2)))
    rm2 = float(np.sqrt(np.mean((points[k2] @ n - db) ** 2)))
    return n, float(da), float(db), k1, k2, rm1, rm2


def verify_points(points: np.ndarray, spec: ArtifactSpec, *, box_min=None, box_max=None,
                  trim_sigma: float = 4.0) -> ArtifactResult:
    """Fit ``spec`` to ``points`` (N,3) mm in the workpiece frame; size deviation and RMSE."""
    pts = np.asarray(points, dtype=np.float64)
    keep0 = crop_box(pts, box_min, box_max)
    pts = pts[keep0]
    n_all = int(keep0.sum())
    if n_all < 50:
        raise VerificationError(f"{spec.kind}: only {n_all} points after cropping; is this the right scan?")
    if spec.kind == "plane":
        return verify_plane(pts, spec.plane_point, spec.plane_normal, trim_sigma=trim_sigma)
    if spec.kind == "sphere":
        c, r, keep = fit_sphere_free(pts, trim_sigma)
        res = np.linalg.norm(pts[keep] - c, axis=1) - r
        size = r
        details = {"center_mm": c.tolist()}
    elif spec.kind == "cylinder":
        p0, d, r, keep = fit_cylinder(pts, trim_sigma)
        w = pts[keep] - p0
        res = np.linalg.norm(w - np.outer(w @ d, d), axis=1) - r
        size = 2 * r
        details = {"axis_point_mm": p0.tolist(), "axis_dir": d.tolist()}
    elif spec.kind == "step":
        n, d1, d2, k1, k2, rm1, rm2 = fit_step(pts, spec.nominal_mm, trim_sigma)
        keep = k1 | k2
        size = abs(d2 - d1)
        res = None
        details = {"normal": n.tolist(), "plane_rmse_mm": [rm1, rm2],
                   "plane_points": [int(k1.sum()), int(k2.sum())]}
    else:  # pragma: no cover - parse_artifact guards
        raise VerificationError(f"unknown artifact {spec.kind}")
    if spec.kind == "step":
        rmse = 0.5 * (details["plane_rmse_mm"][0] + details["plane_rmse_mm"][1])
    else:
        rmse = float(np.sqrt(np.mean(res**2)))
    details["trimmed_fraction"] = float(1.0 - keep.sum() / max(n_all, 1))
    return ArtifactResult(
        kind=spec.kind,
        nominal_mm=spec.nominal_mm,
        size_mm=float(size),
        deviation_mm=float(size - spec.nominal_mm),
        rmse_mm=rmse,
        n_points=n_all,
        n_used=int(keep.sum()),
        details=details,
    )


# ---------------------------------------------------------------- plane (free-form verification)
class _PlaneFit:
    """Orthogonal (total least squares) plane: params = (centroid (3), unit normal (3))."""

    @staticmethod
    def residuals(p, pts):
        return (pts - p[:3]) @ p[3:6]

    def __call__(self, pts, p0):
        c = pts.mean(axis=0)
        # smallest right singular vector of the centred points = the TLS normal
        _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
        n = vt[2]
        if p0 is not None and n @ p0[3:6] < 0:
            n = -n
        elif p0 is None and n[2] < 0:
            n = -n
        return np.r_[c, n], None


def fit_plane(points: np.ndarray, trim_sigma: float = 4.0):
    """Orthogonal-distance plane fit with MAD trimming (spikes, edge points).

    Returns (point on the plane = centroid of the kept points (3,), unit normal (3,), keep)."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 3:
        raise VerificationError(f"plane: only {len(pts)} points")
    p, keep = _trimmed(_PlaneFit(), pts, trim_sigma)
    return p[:3], p[3:6], keep


def verify_plane(points: np.ndarray, true_point=None, true_normal=None, *,
                 trim_sigma: float = 4.0) -> ArtifactResult:
    """Fit a plane (orthogonal, trimmed) and compare it with a known plane.

    Form: ``rmse_mm`` = RMS of the orthogonal residuals of the kept points to the fitted
    plane; ``details['flatness_mm']`` = their peak-to-valley (max − min). Position (with a
    true plane, point + normal): ``deviation_mm`` = ``size_mm`` = the offset of the fitted
    plane along the true normal, measured at the kept points' centroid
    (``n_true · (centroid − true_point)``; positive = towards the true normal's side) and
    ``details['tilt_rad']`` = the angle between the fitted and the true normal. Without a
    true plane both are NaN. ``nominal_mm`` is 0.
    """
    pts = np.asarray(points, dtype=np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < 50:
        raise VerificationError(f"plane: only {len(pts)} points")
    c, n, keep = fit_plane(pts, trim_sigma)
    r = (pts[keep] - c) @ n
    off = tilt = float("nan")
    if true_point is not None and true_normal is not None:
        nt = np.asarray(true_normal, dtype=np.float64).reshape(3)
        nt = nt / np.linalg.norm(nt)
        off = float(nt @ (c - np.asarray(true_point, dtype=np.float64).reshape(3)))
        tilt = float(np.arccos(min(1.0, abs(float(n @ nt)))))
        if n @ nt < 0:
            n = -n
    return ArtifactResult(kind="plane", nominal_mm=0.0, size_mm=off, deviation_mm=off,
                          rmse_mm=float(np.sqrt(np.mean(r * r))), n_points=int(len(pts)),
                          n_used=int(keep.sum()),
                          details={"point_mm": c.tolist(), "normal": n.tolist(),
                                   "flatness_mm": float(r.max() - r.min()), "tilt_rad": tilt,
                                   "trimmed_fraction": float(1.0 - keep.sum() / len(pts))})
