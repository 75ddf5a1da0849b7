"""Is a time offset observable from a scan's motion? (the check Kernel 1 runs before it
solves for δ; :mod:`.timeoffset` is the rest of the time-offset estimation)."""

from __future__ import annotations

import numpy as np

__all__ = ["check_observability", "MIN_REVERSAL_FRACTION", "MIN_SPEED_MM_S"]

#: Each direction along the dominant motion axis must hold at least this fraction of the
#: moving points for δ to be observable.
MIN_REVERSAL_FRACTION = 0.1

#: Speeds below this (mm/s) count as standing still.
MIN_SPEED_MM_S = 0.05


def check_observability(tool_velocity: np.ndarray, *, min_fraction: float = MIN_REVERSAL_FRACTION,
                        min_speed: float = MIN_SPEED_MM_S, min_points: int = 100
                        ) -> tuple[bool, str]:
    """Is a time offset observable from a scan with these per-point velocities?

    A time offset moves every point by v·δ. If the motion never reverses, that shift is
    (nearly) the same for all points — a translation, absorbed by the hand-eye translation.
    The test: the dominant motion axis e₁ (largest eigenvector of the second moment
    ``mean(û ûᵀ)`` of the unit velocity directions û of the moving points, a sign-free
    average) must be travelled in BOTH directions, each by at least ``min_fraction`` of
    the moving points (|û·e₁| > 0.1 counts). The spread of the directions (smallest and
    largest eigenvalues of their covariance after removing the mean direction) is
    reported in the reason for diagnosis.

    Why reversal and not only a well-conditioned Jacobian: on curved sweeps (the calibration
    arcs) a unidirectional scan still constrains δ weakly through the curvature — the shift
    v·δ turns with the arc, which a translation cannot absorb (simulator: multiple
    correlation of δ with the hand-eye 0.96, std 13 µs without systematic errors) — but the
    sensor's systematic errors then leak into δ (simulator, default error field: δ off by
    +0.40 ms ± 0.07 ms). With reversal the forward / backward split measures δ directly
    (correlation 0.04–0.2, error < 0.01 ms after the IABC iterations).

    Args:
        tool_velocity: (N, 3) mm/s.
        min_fraction: least share of the moving points in each direction along e₁.
        min_speed: mm/s below which a point counts as standing still.
        min_points: fewest moving points.
    Returns:
        (observable, reason): reason is '' when observable, else one line.
    """
    v = np.asarray(tool_velocity, dtype=np.float64).reshape(-1, 3)
    v = v[np.all(np.isfinite(v), axis=1)]
    speed = np.linalg.norm(v, axis=1)
    moving = speed > float(min_speed)
    n_mov = int(np.count_nonzero(moving))
    if n_mov < max(int(min_points), 1) or n_mov < 0.1 * max(v.shape[0], 1):
        return False, (f"time offset not observable: the tool hardly moves while profiles are "
                       f"recorded ({n_mov} of {v.shape[0]} points faster than {min_speed:g} mm/s)")
    u = v[moving] / speed[moving, None]
    M = u.T @ u / n_mov
    w, V = np.linalg.eigh(M)
    e1 = V[:, -1]
    proj = u @ e1
    pos = float(np.mean(proj > 0.1))
    neg = float(np.mean(proj < -0.1))
    spread = np.linalg.eigvalsh(np.cov(u.T, bias=True))
    lo, hi = min(pos, neg), max(pos, neg)
    if lo < float(min_fraction):
        axis = ", ".join(f"{c:+.2f}" for c in (e1 if e1[np.argmax(np.abs(e1))] > 0 else -e1))
        return False, (f"time offset not observable: the motion does not reverse along its main "
                       f"axis [{axis}] ({100 * hi:.0f} % of the moving points one way, "
                       f"{100 * lo:.1f} % the other, need >= {100 * min_fraction:.0f} % each; "
                       f"direction spread {spread[0]:.3g}..{spread[-1]:.3g}); with every sweep in "
                       f"one direction an offset is a shift along the motion that the hand-eye "
                       f"translation absorbs: scan serpentine to estimate it")
    return True, ""
