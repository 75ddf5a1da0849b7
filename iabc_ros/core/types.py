"""Shared data types. Inside the library lengths are mm, angles rad, stamps int64 ns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Scan", "EncoderTrack", "HandEye"]


@dataclass
class Scan:
    """A sequence of laser profiles with valid points stored flat (CSR layout).

    Attributes:
        stamp_ns: (P,) int64 header stamps of the profiles.
        offsets: (P+1,) int64; points of profile i are ``offsets[i]:offsets[i+1]``.
        x_s, z_s: (N,) float64 point coordinates in the sensor frame, mm.
        pixel: (N,) int32 flat index of each point inside its profile (row*width+col).
        height, width: (P,) int32 PointCloud2 shape of each profile.
        frame_id: frame of the input profiles.
    """

    stamp_ns: np.ndarray
    offsets: np.ndarray
    x_s: np.ndarray
    z_s: np.ndarray
    pixel: np.ndarray
    height: np.ndarray
    width: np.ndarray
    frame_id: str = "lds"

    def __post_init__(self) -> None:
        self.stamp_ns = np.asarray(self.stamp_ns, dtype=np.int64)
        self.offsets = np.asarray(self.offsets, dtype=np.int64)
        self.x_s = np.asarray(self.x_s, dtype=np.float64)
        self.z_s = np.asarray(self.z_s, dtype=np.float64)
        self.pixel = np.asarray(self.pixel, dtype=np.int32)
        self.height = np.asarray(self.height, dtype=np.int32)
        self.width = np.asarray(self.width, dtype=np.int32)
        p = self.stamp_ns.shape[0]
        if self.offsets.shape != (p + 1,) or self.height.shape != (p,) or self.width.shape != (p,):
            raise ValueError("Scan: stamp_ns, offsets, height, width disagree in length")
        n = int(self.offsets[-1]) if p else 0
        if not (self.x_s.shape == self.z_s.shape == self.pixel.shape == (n,)):
            raise ValueError("Scan: point arrays disagree with offsets")

    @property
    def n_profiles(self) -> int:
        return int(self.stamp_ns.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.x_s.shape[0])

    def profile_index(self) -> np.ndarray:
        """(N,) int64 index of the profile each point belongs to."""
        return np.repeat(np.arange(self.n_profiles, dtype=np.int64), np.diff(self.offsets))

    def points_per_profile(self) -> np.ndarray:
        return np.diff(self.offsets)

    def select_profiles(self, mask: np.ndarray) -> "Scan":
        """A new Scan with only the profiles where ``mask`` (P,) bool is true."""
        mask = np.asarray(mask, dtype=bool)
        keep_pts = np.repeat(mask, np.diff(self.offsets))
        counts = np.diff(self.offsets)[mask]
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        return Scan(
            stamp_ns=self.stamp_ns[mask],
            offsets=offsets,
            x_s=self.x_s[keep_pts],
            z_s=self.z_s[keep_pts],
            pixel=self.pixel[keep_pts],
            height=self.height[mask],
            width=self.width[mask],
            frame_id=self.frame_id,
        )

    @staticmethod
    def empty(frame_id: str = "lds") -> "Scan":
        z = np.zeros(0)
        return Scan(np.zeros(0, np.int64), np.zeros(1, np.int64), z, z, np.zeros(0, np.int32),
                    np.zeros(0, np.int32), np.zeros(0, np.int32), frame_id)

    @staticmethod
    def concatenate(scans: "list[Scan]") -> "Scan":
        """Join scans in the given order (stamps are not re-sorted)."""
        if not scans:
            return Scan.empty()
        counts = np.concatenate([np.diff(s.offsets) for s in scans])
        return Scan(
            stamp_ns=np.concatenate([s.stamp_ns for s in scans]),
            offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            x_s=np.concatenate([s.x_s for s in scans]),
            z_s=np.concatenate([s.z_s for s in scans]),
            pixel=np.concatenate([s.pixel for s in scans]),
            height=np.concatenate([s.height for s in scans]),
            width=np.concatenate([s.width for s in scans]),
            frame_id=scans[0].frame_id,
        )


@dataclass
class EncoderTrack:
    """Axis encoder samples.

    Attributes:
        stamp_ns: (M,) int64 sample stamps, strictly increasing after validation.
        position: (M, 3) float64 tool position p_T (X, Y, Z axis), mm.
    """

    stamp_ns: np.ndarray
    position: np.ndarray

    def __post_init__(self) -> None:
        self.stamp_ns = np.asarray(self.stamp_ns, dtype=np.int64)
        self.position = np.asarray(self.position, dtype=np.float64).reshape(-1, 3)
        if self.position.shape[0] != self.stamp_ns.shape[0]:
            raise ValueError("EncoderTrack: stamps and positions disagree in length")

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


@dataclass
class HandEye:
    """Hand-eye parameters ``tool_T_lds``: P_T = t + Rx(a) Ry(b) Rz(c) P_S.

    Attributes:
        translation: (3,) t_TS in mm.
        angles: (3,) (a, b, c) in rad.
    """

    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    angles: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.translation = np.asarray(self.translation, dtype=np.float64).reshape(3)
        self.angles = np.asarray(self.angles, dtype=np.float64).reshape(3)

    @property
    def params(self) -> np.ndarray:
        """(6,) [tx, ty, tz, a, b, c] (mm, rad)."""
        return np.concatenate([self.translation, self.angles])

    @staticmethod
    def from_params(p: np.ndarray) -> "HandEye":
        p = np.asarray(p, dtype=np.float64)
        return HandEye(p[:3].copy(), p[3:6].copy())

    @property
    def rotation(self) -> np.ndarray:
        from .geometry import euler_xyz_to_matrix

        return euler_xyz_to_matrix(self.angles)

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous tool_T_lds (translation in mm)."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m
