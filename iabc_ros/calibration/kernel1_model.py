"""Kernel 1's least-squares model: the sphere residuals of the hand-eye parameters (TLS or
LLS, optionally the radius and the time offset), their analytic Jacobian, the chunked
evaluation over all points of a large scan (Gauss-Newton on the normal equations), and the
covariance of the solution. :mod:`.kernel1` solves with it."""

from __future__ import annotations

import numpy as np

#: Most Gauss-Newton passes over all points in stage 2.
MAX_STAGE2_PASSES = 30
#: points per chunk when :class:`ChunkedModel` is not told otherwise
DEFAULT_CHUNK_POINTS = 32_768

__all__ = ["Model", "ChunkedModel", "covariance", "covariance_from_r", "refine_all_points",
           "rotation_derivatives", "f64", "DEFAULT_CHUNK_POINTS", "MAX_STAGE2_PASSES"]


def rotation_derivatives(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R = Rx(a)Ry(b)Rz(c) and its partial derivatives → (R (3,3), dR (3,3,3) with dR[k] = ∂R/∂θ_k)."""
    a, b, c = np.asarray(angles, dtype=np.float64)
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    Rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    dRx = np.array([[0, 0, 0], [0, -sa, -ca], [0, ca, -sa]])
    dRy = np.array([[-sb, 0, cb], [0, 0, 0], [-cb, 0, -sb]])
    dRz = np.array([[-sc, -cc, 0], [cc, -sc, 0], [0, 0, 0]])
    R = Rx @ Ry @ Rz
    dR = np.stack([dRx @ Ry @ Rz, Rx @ dRy @ Rz, Rx @ Ry @ dRz])
    return R, dR


def f64(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


class Model:
    """Residuals and analytic Jacobian of the sphere constraint (cached per parameter vector).

    Structure-of-arrays layout (separate x, y, z vectors): small (N,3)@(3,3) products are
    slow in numpy, element-wise vector arithmetic is not.
    """

    def __init__(self, x_s, z_s, p, center, radius, residual, estimate_radius,
                 velocity=None, dt0=0.0):
        self.x_s = np.ascontiguousarray(x_s)
        self.z_s = np.ascontiguousarray(z_s)
        pc = p - center            # p_T − c
        self.px = np.ascontiguousarray(pc[:, 0])
        self.py = np.ascontiguousarray(pc[:, 1])
        self.pz = np.ascontiguousarray(pc[:, 2])
        self.radius = radius
        self.residual = residual
        self.est_r = estimate_radius
        # optional time offset: p(δ) = p + velocity (δ − dt0), δ = x[self.k_dt]
        self.est_dt = velocity is not None
        self.k_dt = 7 if estimate_radius else 6
        self.dt0 = float(dt0)
        if self.est_dt:
            self.vx = np.ascontiguousarray(velocity[:, 0])
            self.vy = np.ascontiguousarray(velocity[:, 1])
            self.vz = np.ascontiguousarray(velocity[:, 2])
        self._key = None

    def _eval(self, x):
        key = x.tobytes()
        if key != self._key:
            R, dR = rotation_derivatives(x[3:6])
            xs, zs = self.x_s, self.z_s
            v = [self.px + x[0] + xs * R[0, 0] + zs * R[0, 2],
                 self.py + x[1] + xs * R[1, 0] + zs * R[1, 2],
                 self.pz + x[2] + xs * R[2, 0] + zs * R[2, 2]]
            if self.est_dt:
                s = x[self.k_dt] - self.dt0
                v = [v[0] + s * self.vx, v[1] + s * self.vy, v[2] + s * self.vz]
            d = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
            self._key, self._v, self._d, self._dR = key, v, d, dR
        return self._v, self._d, self._dR

    def r(self, x):
        return x[6] if self.est_r else self.radius

    def fun(self, x):
        v, d, _ = self._eval(x)
        r = self.r(x)
        if self.residual == "tls":
            return d - r
        return d * d - r * r

    def jac(self, x):
        v, d, dR = self._eval(x)
        n = d.shape[0]
        if self.residual == "tls":
            inv = 1.0 / np.where(d > 0, d, 1.0)
            g = [v[0] * inv, v[1] * inv, v[2] * inv]
        else:
            g = [2.0 * v[0], 2.0 * v[1], 2.0 * v[2]]
        J = np.empty((n, 6 + int(self.est_r) + int(self.est_dt)), order="F")
        J[:, 0], J[:, 1], J[:, 2] = g
        xs, zs = self.x_s, self.z_s
        for k in range(3):
            a = dR[k][:, 0]   # ∂R/∂θ_k e1
            b = dR[k][:, 2]   # ∂R/∂θ_k e3
            J[:, 3 + k] = (xs * (g[0] * a[0] + g[1] * a[1] + g[2] * a[2])
                           + zs * (g[0] * b[0] + g[1] * b[1] + g[2] * b[2]))
        if self.est_r:
            J[:, 6] = -1.0 if self.residual == "tls" else -2.0 * x[6]
        if self.est_dt:
            J[:, self.k_dt] = g[0] * self.vx + g[1] * self.vy + g[2] * self.vz
        return J

    def tls(self, x):
        _, d, _ = self._eval(x)
        return d - self.r(x)


def covariance(J: np.ndarray, res: np.ndarray) -> tuple[np.ndarray, float]:
    """``s² (JᵀJ)⁻¹`` from the column-scaled Jacobian; returns (cov, condition number).

    Scaled to unit columns, then QR (the k×k factor R has the singular values of J_s) and
    the SVD of R: stable up to condition numbers ~1e15, unlike the eigenvalues of JᵀJ."""
    n, k = J.shape
    scale = np.sqrt(np.einsum("ij,ij->j", J, J))
    scale = np.where(scale > 0, scale, 1.0)
    Js = J / scale
    Rf = np.linalg.qr(Js, mode="r")
    _, sv, Vt = np.linalg.svd(Rf)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    s2 = float(res @ res) / max(n - k, 1)
    with np.errstate(divide="ignore", over="ignore"):
        inv = np.where(sv > 0, 1.0 / np.where(sv > 0, sv, 1.0) ** 2, np.inf)
        cov_s = (Vt.T * inv) @ Vt
    cov = s2 * cov_s / np.outer(scale, scale)
    return cov, cond


def covariance_from_r(Rf: np.ndarray, ss: float, n: int) -> tuple[np.ndarray, float]:
    """:func:`covariance` from the R factor of J (TSQR) and ``ss = Σ e²``: the column norms
    of R are those of J, so ``R / scale`` is the R factor of the column-scaled Jacobian."""
    k = Rf.shape[1]
    scale = np.sqrt(np.einsum("ij,ij->j", Rf, Rf))
    scale = np.where(scale > 0, scale, 1.0)
    _, sv, Vt = np.linalg.svd(Rf / scale)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    s2 = float(ss) / max(n - k, 1)
    with np.errstate(divide="ignore", over="ignore"):
        inv = np.where(sv > 0, 1.0 / np.where(sv > 0, sv, 1.0) ** 2, np.inf)
        cov_s = (Vt.T * inv) @ Vt
    cov = s2 * cov_s / np.outer(scale, scale)
    return cov, cond


class ChunkedModel:
    """The residuals and Jacobian of :class:`Model`, evaluated chunk by chunk over all N
    points; a pass accumulates only k×k / k sums (no (N, k) or (N, 3) temporaries).

    Inputs are referenced, not copied (float32 allowed: each chunk is upcast to float64)."""

    def __init__(self, x_s, z_s, p, center, radius, residual, estimate_radius,
                 velocity=None, dt0=0.0, chunk: int | None = None):
        self.x_s, self.z_s, self.p = x_s, z_s, p
        self.c = np.asarray(center, dtype=np.float64)
        self.radius = radius
        self.residual = residual
        self.est_r = estimate_radius
        self.vel = velocity
        self.est_dt = velocity is not None
        self.k_dt = 7 if estimate_radius else 6
        self.k = 6 + int(estimate_radius) + int(self.est_dt)
        self.dt0 = float(dt0)
        self.n = x_s.shape[0]
        self.chunk = int(DEFAULT_CHUNK_POINTS if chunk is None else chunk)

    def _chunk(self, x, R, dR, sl):
        xs = f64(self.x_s[sl])
        zs = f64(self.z_s[sl])
        pc = f64(self.p[sl])
        c = self.c
        v0 = pc[:, 0] + (x[0] - c[0]) + xs * R[0, 0] + zs * R[0, 2]
        v1 = pc[:, 1] + (x[1] - c[1]) + xs * R[1, 0] + zs * R[1, 2]
        v2 = pc[:, 2] + (x[2] - c[2]) + xs * R[2, 0] + zs * R[2, 2]
        if self.est_dt:
            vel = f64(self.vel[sl])
            s = x[self.k_dt] - self.dt0
            v0 = v0 + s * vel[:, 0]
            v1 = v1 + s * vel[:, 1]
            v2 = v2 + s * vel[:, 2]
        d = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        r = x[6] if self.est_r else self.radius
        tls = d - r
        if self.residual == "tls":
            e = tls
            inv = 1.0 / np.where(d > 0, d, 1.0)
            g0, g1, g2 = v0 * inv, v1 * inv, v2 * inv
        else:
            e = d * d - r * r
            g0, g1, g2 = 2.0 * v0, 2.0 * v1, 2.0 * v2
        J = np.empty((d.shape[0], self.k), order="F")
        J[:, 0], J[:, 1], J[:, 2] = g0, g1, g2
        for k in range(3):
            a = dR[k][:, 0]
            b = dR[k][:, 2]
            J[:, 3 + k] = (xs * (g0 * a[0] + g1 * a[1] + g2 * a[2])
                           + zs * (g0 * b[0] + g1 * b[1] + g2 * b[2]))
        if self.est_r:
            J[:, 6] = -1.0 if self.residual == "tls" else -2.0 * x[6]
        if self.est_dt:
            J[:, self.k_dt] = g0 * vel[:, 0] + g1 * vel[:, 1] + g2 * vel[:, 2]
        return e, J, tls

    def accumulate(self, x, huber_scale: float | None = None, tls_out: np.ndarray | None = None,
                   qr: bool = False):
        """One pass over all points at x → (cost, JᵀWJ, JᵀWe, Σe², R of J or None).

        cost = ½ Σ e² (linear) or scipy's Huber cost ½ Σ ρ (``huber_scale`` = f_scale in
        the residual's unit); W = IRLS Huber weights (1 for linear). ``tls_out`` (N,)
        receives the TLS residuals; ``qr`` accumulates the R factor of the unweighted J."""
        R, dR = rotation_derivatives(x[3:6])
        k = self.k
        A = np.zeros((k, k))
        b = np.zeros(k)
        cost = 0.0
        ss = 0.0
        Rf = None
        for i in range(0, self.n, self.chunk):
            sl = slice(i, min(i + self.chunk, self.n))
            e, J, tls = self._chunk(x, R, dR, sl)
            if tls_out is not None:
                tls_out[sl] = tls
            e2 = float(e @ e)
            ss += e2
            if huber_scale is None:
                cost += 0.5 * e2
                A += J.T @ J
                b += J.T @ e
            else:
                fs = huber_scale
                ae = np.abs(e)
                inl = ae <= fs
                w = np.where(inl, 1.0, fs / np.where(inl, 1.0, ae))
                cost += 0.5 * float(np.sum(np.where(inl, e * e, 2.0 * fs * ae - fs * fs)))
                Jw = J * w[:, None]
                A += Jw.T @ J
                b += Jw.T @ e
            if qr:
                Rc = np.linalg.qr(J, mode="r")
                Rf = Rc if Rf is None else np.linalg.qr(np.vstack([Rf, Rc]), mode="r")
        return cost, A, b, ss, Rf


def gn_step(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Gauss-Newton step of the normal equations A dx = −b (column-equilibrated, lstsq)."""
    dscale = np.sqrt(np.clip(np.diag(A), 0.0, None))
    dscale = np.where(dscale > 0, dscale, 1.0)
    As = A / np.outer(dscale, dscale)
    sol = np.linalg.lstsq(As, -b / dscale, rcond=1e-15)[0]
    return sol / dscale


def refine_all_points(model: ChunkedModel, x0: np.ndarray, lb: np.ndarray | None,
                       ub: np.ndarray | None, huber_scale: float | None,
                       xtol: float = 1e-12, ftol: float = 1e-12) -> tuple[np.ndarray, int]:
    """Stage 2 of the two-stage path (module docstring) → (x, passes over all points)."""
    x = np.asarray(x0, dtype=np.float64).copy()
    cost, A, b, _, _ = model.accumulate(x, huber_scale)
    passes = 1
    while passes < MAX_STAGE2_PASSES:
        dx = gn_step(A, b)
        if not np.all(np.isfinite(dx)):
            break
        accepted = False
        converged = False
        for _ in range(10):
            x_new = x + dx
            if lb is not None:
                x_new = np.clip(x_new, lb, ub)
            if np.linalg.norm(x_new - x) <= xtol * (xtol + np.linalg.norm(x)):
                converged = True
                break
            cost_n, A_n, b_n, _, _ = model.accumulate(x_new, huber_scale)
            passes += 1
            # the sum of N squares carries round-off ~1e-16 sqrt(N): tolerate that much
            if cost_n <= cost * (1.0 + 1e-13):
                accepted = True
                break
            dx = 0.5 * dx
            if passes >= MAX_STAGE2_PASSES:
                break
        if converged or not accepted:
            break
        dcost = cost - cost_n
        x, cost, A, b = x_new, cost_n, A_n, b_n
        if abs(dcost) <= ftol * cost:
            break
    return x, passes
