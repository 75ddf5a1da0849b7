"""The simulated laser-line sensor and one scan along a path: clocks, ray casting, the error
field, noise, dropouts and spikes (DESIGN §5). ROS-free, vectorised numpy, deterministic in
a seed; lengths mm, angles rad, stamps int64 ns.

Sensor model (LJ-V7060-like, frame S of docs/ARCHITECTURE.md)
    * laser plane = XZ of S, virtual emission point L_S = (0, 0, z_L), z_L = 80 mm;
    * ``n_pixels`` rays (default 800), each a fixed ray from L_S in the XZ plane, equally
      spaced in x at the reference plane z_s = 0 over ±``half_width_ref`` (7.5 mm), so x_s
      spans ±6.75 mm at z_s = +8 and ±8.25 mm at z_s = -8;
    * measuring range z_s ∈ ``z_range`` = [-8, +8] mm (d_SZ ∈ [72, 88] mm); hits outside it
      are absent (NaN in a bag);
    * each ray is cast against the scene (nearest hit with t > 0); the surface normal of the
      hit gives the features (x_s, d_SZ, α, β) *at the true point*; the reported point is
      ``true - Δ(features)`` (error field, :mod:`iabc_ros.sim.errorfield`; true = measured + Δ);
    * Gaussian noise along z_s (``noise_mm``, 1.5 µm) and x_s (``noise_x_mm``, 0.5 µm);
    * dropouts: probability ``dropout_base`` everywhere plus
      ((θ - θ_start)/(θ_full - θ_start))² for an incidence angle θ (between the ray and the
      normal) above ``dropout_start_deg`` = 45°, all points dropped above
      ``dropout_full_deg`` = 75°;
    * spikes: a fraction ``spike_fraction`` (1e-4) of points displaced along the ray by
      ±U(0.05, 0.5) mm;
    * no occlusion of the receiver (triangulation shadowing) and no multiple reflections;
      nothing is quantised.

Clocks
    The tool follows a :class:`~iabc_ros.plan.paths.Trajectory`; profiles are exposed only
    while it is on a recording segment (``record_transitions=True`` records the moves in
    between too). Encoders are sampled at ``encoder_rate_hz`` (1 kHz) over the whole path on
    their own clock; profiles at ``profile_rate_hz`` (500 Hz) on theirs with a random phase;
    both stamps are int64 ns since ``epoch_ns`` (a realistic ROS time). A profile's true pose
    is the trajectory at its exposure time; its header stamp is exposure +
    ``stamp_latency_s``.

Scan layout: one organised 1 × n_pixels profile per exposure (``Scan.pixel`` = column);
dropped / out-of-range pixels are absent from the Scan (NaN in a bag). Memory: the in-memory
truth keeps per-point float64 arrays, ≈ 250 B per valid point at peak (the paper's full
path at 800 px / 500 Hz, 16 M points, needs ≈ 4 GB and ≈ 40 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from .errorfield import DefaultField, ErrorField
from .scene import Artifact, Box, Cylinder, Sphere, StepGauge
from ..core.errors import SimulationError
from ..core.types import EncoderTrack, HandEye, Scan
from ..plan.paths import Trajectory, default_hand_eye

__all__ = [
    "SimConfig",
    "pixel_directions",
    "incidence_features",
    "cast_rays",
    "simulate_scan",
    "ScenePose",
    "DEFAULT_EPOCH_NS",
]

#: 2023-11-14T22:13:20Z — a realistic ROS time
DEFAULT_EPOCH_NS = 1_700_000_000_000_000_000

#: a moving scene's rigid pose: (P,) seconds from the recording's start -> (R (P, 3, 3),
#: a (3,) or (P, 3)), the scene's points at those times being ``a + R p`` (mm, W)
ScenePose = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass
class SimConfig:
    """Sensor, clocks and truth of one simulated scan (mm, rad, s)."""

    hand_eye: HandEye = field(default_factory=default_hand_eye)
    error_field: ErrorField = field(default_factory=DefaultField)
    z_L: float = 80.0
    n_pixels: int = 800
    half_width_ref: float = 7.5
    z_range: tuple[float, float] = (-8.0, 8.0)
    noise_mm: float = 0.0015
    noise_x_mm: float = 0.0005
    dropout_base: float = 5e-4
    dropout_start_deg: float = 45.0
    dropout_full_deg: float = 75.0
    spike_fraction: float = 1e-4
    spike_range_mm: tuple[float, float] = (0.05, 0.5)
    profile_rate_hz: float = 500.0
    encoder_rate_hz: float = 1000.0
    encoder_jitter_s: float = 0.0
    encoder_noise_mm: float = 0.0
    stamp_latency_s: float = 0.0
    record_transitions: bool = False
    epoch_ns: int = DEFAULT_EPOCH_NS
    frame_id: str = "lds"
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        """SI, unit-named (for truth.yaml)."""
        return {
            "emitter_z_m": self.z_L * 1e-3,
            "n_pixels": int(self.n_pixels),
            "half_width_ref_m": self.half_width_ref * 1e-3,
            "z_range_m": [self.z_range[0] * 1e-3, self.z_range[1] * 1e-3],
            "noise_z_m": self.noise_mm * 1e-3,
            "noise_x_m": self.noise_x_mm * 1e-3,
            "dropout_base": self.dropout_base,
            "dropout_start_rad": math.radians(self.dropout_start_deg),
            "dropout_full_rad": math.radians(self.dropout_full_deg),
            "spike_fraction": self.spike_fraction,
            "spike_range_m": [self.spike_range_mm[0] * 1e-3, self.spike_range_mm[1] * 1e-3],
            "profile_rate_hz": self.profile_rate_hz,
            "encoder_rate_hz": self.encoder_rate_hz,
            "encoder_jitter_s": self.encoder_jitter_s,
            "encoder_noise_m": self.encoder_noise_mm * 1e-3,
            "stamp_latency_s": self.stamp_latency_s,
            "record_transitions": bool(self.record_transitions),
            "epoch_ns": int(self.epoch_ns),
            "frame_id": self.frame_id,
            "seed": int(self.seed),
        }


def pixel_directions(n_pixels: int = 800, z_L: float = 80.0, half_width_ref: float = 7.5) -> np.ndarray:
    """(n, 3) unit ray directions in S from L_S: equally spaced in x at z_s = 0, y = 0."""
    x = np.linspace(-half_width_ref, half_width_ref, int(n_pixels))
    d = np.stack([x, np.zeros_like(x), np.full_like(x, -z_L)], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def incidence_features(x_s: ArrayLike, z_s: ArrayLike, normal_s: ArrayLike,
                       z_L: float = 80.0) -> tuple[np.ndarray, ...]:
    """IABC features of points P_S = (x_s, 0, z_s) (x_s, z_s (N,)) with unit normals n
    (N, 3) in S.

    The normal is flipped, where needed, to face the sensor (n · I > 0).

    Returns:
        (dsz, alpha, beta, incidence), each (N,): d_SZ = z_L - z_s; α = atan2(I_z n_x - I_x n_z,
        I_x n_x + I_z n_z) with I = L_S - P_S; β = atan2(-n_y, n_z); incidence = angle
        between I and n (rad).
    """
    x_s = np.asarray(x_s, dtype=np.float64)
    z_s = np.asarray(z_s, dtype=np.float64)
    n = np.asarray(normal_s, dtype=np.float64).reshape(-1, 3)
    Ix = -x_s
    Iz = z_L - z_s
    dot = Ix * n[:, 0] + Iz * n[:, 2]
    flip = dot < 0
    if np.any(flip):
        n = np.where(flip[:, None], -n, n)
        dot = np.where(flip, -dot, dot)
    alpha = np.arctan2(Iz * n[:, 0] - Ix * n[:, 2], dot)
    beta = np.arctan2(-n[:, 1], n[:, 2])
    inc = np.arccos(np.clip(dot / np.hypot(Ix, Iz) / np.linalg.norm(n, axis=1), -1.0, 1.0))
    return Iz, alpha, beta, inc


# =========================================================================== ray casting


def cast_rays(scene: Sequence[Artifact], origins_w: np.ndarray, dirs_w: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit over the scene of the rays ``origins_w`` + t ``dirs_w`` ((M, 3) each,
    directions unit): (t (M,), normal_w (M, 3), artifact index (M,), -1 = miss)."""
    best_t = np.full(origins_w.shape[0], np.inf)
    best_n = np.zeros_like(origins_w)
    which = np.full(origins_w.shape[0], -1, dtype=np.int32)
    for i, art in enumerate(scene):
        t, n = art.intersect(origins_w, dirs_w)
        m = t < best_t
        best_t = np.where(m, t, best_t)
        best_n[m] = n[m]
        which[m] = i
    return best_t, best_n, which


def _as_scene(scene: Artifact | Sequence[Artifact]) -> list[Artifact]:
    if isinstance(scene, (Sphere, Cylinder, StepGauge, Box)):
        return [scene]
    return list(scene)


def _clock_stamps(t_start_ns: int, period_ns: float, phase_ns: float, windows_ns: list[tuple[int, int]]
                  ) -> np.ndarray:
    """int64 stamps t_start + phase + k·period falling inside any [a, b) window."""
    out = []
    for a, b in windows_ns:
        k0 = math.ceil((a - t_start_ns - phase_ns) / period_ns)
        k1 = math.ceil((b - t_start_ns - phase_ns) / period_ns)
        if k1 > k0:
            k = np.arange(k0, k1, dtype=np.float64)
            out.append(t_start_ns + np.round(phase_ns + k * period_ns).astype(np.int64))
    if not out:
        return np.zeros(0, dtype=np.int64)
    s = np.unique(np.concatenate(out))
    return s


def simulate_scan(scene: Artifact | Sequence[Artifact], path: Trajectory,
                  config: SimConfig | None = None, chunk_rays: int = 1_000_000,
                  scene_pose: ScenePose | None = None) -> tuple[Scan, EncoderTrack, dict[str, Any]]:
    """Simulate one scan of ``scene`` along ``path``.

    Args:
        scene: an artifact or a list of artifacts (mm, W; with ``scene_pose``, in the
            scene's own frame).
        path: the tool trajectory.
        config: sensor / clocks / truth; default ``SimConfig()``.
        chunk_rays: rays processed at once (memory bound).
        scene_pose: the scene moving during the scan (:data:`ScenePose`, e.g. a turning
            table): each profile's rays are cast against the scene at its pose at the
            exposure (the rays are taken into the scene's frame, the normals back into W);
            None = the scene stands still as given.

    Returns:
        (scan, encoders, truth). ``truth`` (mm, rad, in memory) holds: 'hand_eye' (HandEye),
        'error_field' (ErrorField), 'artifacts' (list), 'config' (SimConfig), 'path'
        (summary dict), 'counts' (dict), 'per_profile' {'exposure_ns', 'tool_position'},
        'per_point' {'x_s_true', 'z_s_true', 'dsz', 'alpha', 'beta', 'incidence', 'dx',
        'dz', 'spike', 'artifact', 'p_w_true'}.
    """
    cfg = config if config is not None else SimConfig()
    arts = _as_scene(scene)
    if not arts:
        raise SimulationError("empty scene")
    ss = np.random.SeedSequence([0x51AB, int(cfg.seed)])
    rng_clock, rng_enc, rng_drop, rng_noise, rng_spike = (np.random.default_rng(s) for s in ss.spawn(5))

    he = cfg.hand_eye
    R = he.rotation
    t_TS = he.translation
    L_S = np.array([0.0, 0.0, cfg.z_L])
    d_S = pixel_directions(cfg.n_pixels, cfg.z_L, cfg.half_width_ref)
    D_W = d_S @ R.T
    npx = d_S.shape[0]

    # ---- clocks
    if cfg.profile_rate_hz <= 0 or cfg.encoder_rate_hz <= 0:
        raise SimulationError("rates must be positive")
    if cfg.n_pixels < 1 or cfg.noise_mm < 0 or cfg.noise_x_mm < 0 or not cfg.z_range[0] < cfg.z_range[1]:
        raise SimulationError("bad sensor settings (n_pixels >= 1, noise >= 0, z_range low < high)")
    t0_ns = int(cfg.epoch_ns) + int(rng_clock.integers(0, 10**9))  # random start second
    dur_ns = int(round(path.duration * 1e9))
    windows = path.record_windows(cfg.record_transitions)
    win_ns = [(t0_ns + int(round(a * 1e9)), t0_ns + int(round(b * 1e9))) for a, b in windows]
    p_period = 1e9 / cfg.profile_rate_hz
    e_period = 1e9 / cfg.encoder_rate_hz
    exp_ns = _clock_stamps(t0_ns, p_period, float(rng_clock.uniform(0, p_period)), win_ns)
    enc_ns = _clock_stamps(t0_ns, e_period, float(rng_clock.uniform(0, e_period)), [(t0_ns, t0_ns + dur_ns + 1)])
    if cfg.encoder_jitter_s > 0 and enc_ns.size:
        j = rng_enc.normal(0.0, cfg.encoder_jitter_s * 1e9, enc_ns.size)
        j = np.clip(j, -0.45 * e_period, 0.45 * e_period)
        enc_ns = enc_ns + np.round(j).astype(np.int64)
    enc_pos = path.position((enc_ns - t0_ns) * 1e-9)
    if cfg.encoder_noise_mm > 0:
        enc_pos = enc_pos + rng_enc.normal(0.0, cfg.encoder_noise_mm, enc_pos.shape)
    encoders = EncoderTrack(enc_ns, enc_pos)

    P = exp_ns.shape[0]
    tool = path.position((exp_ns - t0_ns) * 1e-9) if P else np.zeros((0, 3))
    O_W = tool + t_TS + R @ L_S  # (P, 3) emission point per profile
    R_scene = None
    if scene_pose is not None and P:
        R_scene, a_scene = scene_pose((exp_ns - t0_ns) * 1e-9)
        O_W = np.einsum("pji,pj->pi", R_scene, O_W - a_scene)  # into the scene: R_pᵀ (O − a)

    # ---- ray casting, chunked by profiles
    per_chunk = max(1, chunk_rays // npx)
    keep_prof: list[np.ndarray] = []
    keep_pix: list[np.ndarray] = []
    cols: dict[str, list[np.ndarray]] = {k: [] for k in (
        "x_s", "z_s", "x_s_true", "z_s_true", "dsz", "alpha", "beta", "incidence", "dx", "dz",
        "spike", "artifact")}
    counts = {"profiles": int(P), "rays": int(P * npx), "hits": 0, "in_range": 0,
              "dropped_incidence": 0, "spikes": 0, "spikes_out_of_range": 0, "points": 0}
    z_lo, z_hi = cfg.z_range
    th_s, th_f = math.radians(cfg.dropout_start_deg), math.radians(cfg.dropout_full_deg)
    for p0 in range(0, P, per_chunk):
        p1 = min(P, p0 + per_chunk)
        O = np.repeat(O_W[p0:p1], npx, axis=0)
        if R_scene is None:
            D = np.tile(D_W, (p1 - p0, 1))
        else:
            D = np.einsum("kj,pji->pki", D_W, R_scene[p0:p1]).reshape(-1, 3)  # R_pᵀ D
        t, n_w, which = cast_rays(arts, O, D)
        hit = np.isfinite(t)
        counts["hits"] += int(hit.sum())
        pix = np.tile(np.arange(npx, dtype=np.int32), p1 - p0)
        prof = np.repeat(np.arange(p0, p1, dtype=np.int64), npx)
        t = t[hit]
        pix, prof, n_w, which = pix[hit], prof[hit], n_w[hit], which[hit]
        # exact in-plane sensor coordinates of the true hit
        xs_t = t * d_S[pix, 0]
        zs_t = cfg.z_L + t * d_S[pix, 2]
        rng_ok = (zs_t >= z_lo) & (zs_t <= z_hi)
        counts["in_range"] += int(rng_ok.sum())
        xs_t, zs_t, pix, prof, n_w, which, t = (a[rng_ok] for a in (xs_t, zs_t, pix, prof, n_w, which, t))
        if R_scene is not None:
            n_w = np.einsum("nij,nj->ni", R_scene[prof], n_w)  # back out of the scene into W
        n_s = n_w @ R
        dsz, alpha, beta, inc = incidence_features(xs_t, zs_t, n_s, cfg.z_L)
        # dropouts
        frac = np.clip((inc - th_s) / max(th_f - th_s, 1e-12), 0.0, 1.0)
        p_drop = np.where(inc >= th_f, 1.0, cfg.dropout_base + (1 - cfg.dropout_base) * frac ** 2)
        keep = rng_drop.random(inc.shape[0]) >= p_drop
        counts["dropped_incidence"] += int((~keep).sum())
        xs_t, zs_t, pix, prof, which, dsz, alpha, beta, inc = (
            a[keep] for a in (xs_t, zs_t, pix, prof, which, dsz, alpha, beta, inc))
        # systematic error: measured = true - Δ
        dx, dz = cfg.error_field.delta(xs_t, dsz, alpha, beta)
        xs_m = xs_t - dx
        zs_m = zs_t - dz
        k = xs_m.shape[0]
        if cfg.noise_mm > 0:
            zs_m = zs_m + rng_noise.normal(0.0, cfg.noise_mm, k)
        if cfg.noise_x_mm > 0:
            xs_m = xs_m + rng_noise.normal(0.0, cfg.noise_x_mm, k)
        spike = np.zeros(k, dtype=bool)
        if cfg.spike_fraction > 0:
            spike = rng_spike.random(k) < cfg.spike_fraction
            ns = int(spike.sum())
            if ns:
                amp = rng_spike.uniform(cfg.spike_range_mm[0], cfg.spike_range_mm[1], ns)
                amp *= rng_spike.choice([-1.0, 1.0], ns)
                xs_m[spike] += amp * d_S[pix[spike], 0]
                zs_m[spike] += amp * d_S[pix[spike], 2]
            counts["spikes"] += ns
        ok = (zs_m >= z_lo) & (zs_m <= z_hi)
        counts["spikes_out_of_range"] += int((~ok & spike).sum())
        for name, arr in (("x_s", xs_m), ("z_s", zs_m), ("x_s_true", xs_t), ("z_s_true", zs_t),
                          ("dsz", dsz), ("alpha", alpha), ("beta", beta), ("incidence", inc),
                          ("dx", dx), ("dz", dz), ("spike", spike), ("artifact", which)):
            cols[name].append(arr[ok])
        keep_prof.append(prof[ok])
        keep_pix.append(pix[ok])

    cat = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in cols.items()}
    prof = np.concatenate(keep_prof) if keep_prof else np.zeros(0, np.int64)
    pix = np.concatenate(keep_pix) if keep_pix else np.zeros(0, np.int32)
    counts["points"] = int(prof.shape[0])
    offsets = np.zeros(P + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(np.bincount(prof, minlength=P)) if P else []
    stamp_ns = exp_ns + int(round(cfg.stamp_latency_s * 1e9))
    scan = Scan(stamp_ns, offsets, cat["x_s"], cat["z_s"], pix,
                np.ones(P, np.int32), np.full(P, npx, np.int32), cfg.frame_id)
    p_w_true = (tool[prof] + t_TS + np.outer(cat["x_s_true"], R[:, 0])
                + np.outer(cat["z_s_true"], R[:, 2])) if P else np.zeros((0, 3))
    truth = {
        "hand_eye": HandEye(he.translation.copy(), he.angles.copy()),
        "error_field": cfg.error_field,
        "artifacts": arts,
        "config": cfg,
        "path": path.describe(),
        "counts": counts,
        "start_ns": t0_ns,
        "per_profile": {"exposure_ns": exp_ns, "tool_position": tool,
                        "sweep": path.sweep_index((exp_ns - t0_ns) * 1e-9) if P else np.zeros(0, int)},
        "per_point": {**{k: cat[k] for k in ("x_s_true", "z_s_true", "dsz", "alpha", "beta",
                                              "incidence", "dx", "dz")},
                      "spike": cat["spike"].astype(bool), "artifact": cat["artifact"].astype(np.int32),
                      "p_w_true": p_w_true},
    }
    return scan, encoders, truth

