"""Shared data types and the package's plug-in interfaces.

Inside the library lengths are mm, angles rad, stamps int64 ns.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from .geometry import euler_xyz_to_matrix

__all__ = ["Scan", "EncoderTrack", "HandEye", "CellPoints", "ErrorModel", "PositionsAt",
           "Progress"]


@runtime_checkable
class ErrorModel(Protocol):
    """An error model: ``predict(X (N, 4) features) -> (N, 2) (Δx_s, Δz_s) mm``.

    The features are (x_s, d_SZ, α, β) in mm and rad (Algorithm 1). Fitted scikit-learn
    regressors and :class:`~iabc_ros.calibration.modeltable.ModelTable` satisfy it.
    """

    def predict(self, X: np.ndarray) -> np.ndarray: ...


#: ``positions_at(time_offset_s) -> (N, 3)`` tool positions of every point, mm
#: (:class:`~iabc_ros.calibration.timeoffset.PointMotion` is one).
PositionsAt = Callable[[float], np.ndarray]


class Progress(Protocol):
    """``progress(stage, fraction, message)``: long work reports where it is (the CLI prints
    a line, the nodes publish it on ``~/status``)."""

    def __call__(self, stage: str, fraction: float = 0.0, message: str = "") -> None: ...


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

    def sorted_by_stamp(self) -> "Scan":
        """The profiles in stamp order (stable), each profile's points kept together; the
        Scan itself when it is already sorted."""
        if self.n_profiles < 2 or not np.any(np.diff(self.stamp_ns) < 0):
            return self
        order = np.argsort(self.stamp_ns, kind="stable")
        counts = np.diff(self.offsets)[order]
        starts = self.offsets[:-1][order]
        offsets = np.zeros(order.shape[0] + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        # point gather index: for each new profile, its old start + 0..count-1
        take = np.repeat(starts - offsets[:-1], counts) + np.arange(int(offsets[-1]))
        return Scan(self.stamp_ns[order], offsets, self.x_s[take], self.z_s[take],
                    self.pixel[take], self.height[order], self.width[order], self.frame_id)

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

    @property
    def rotation(self) -> np.ndarray:
        return euler_xyz_to_matrix(self.angles)

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous tool_T_lds (translation in mm)."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m


@dataclass
class CellPoints:
    """Synchronised measurement points of the profiles whose pose could be interpolated.

    Attributes:
        scan: the profiles kept (pose known), points in the sensor frame (mm).
        tool_position: (N, 3) p_T of each point's profile, mm.
        profile_position: (P, 3) p_T of each kept profile, mm.
        n_profiles_in: profiles before synchronisation.
        n_outside, n_gap: profiles dropped (outside the encoder record / across a gap).
        encoders: the encoder track the positions were interpolated from (kept so the
            time offset can be re-interpolated, ``timeoffset.PointMotion``); None if unknown.
    """

    scan: Scan
    tool_position: np.ndarray
    profile_position: np.ndarray
    n_profiles_in: int
    n_outside: int
    n_gap: int
    encoders: EncoderTrack | None = None

    @property
    def x_s(self) -> np.ndarray:
        return self.scan.x_s

    @property
    def z_s(self) -> np.ndarray:
        return self.scan.z_s

    @property
    def n_points(self) -> int:
        return self.scan.n_points

    @property
    def n_dropped(self) -> int:
        return self.n_outside + self.n_gap

    def summary(self) -> str:
        return (f"{self.scan.n_profiles} of {self.n_profiles_in} profiles synchronised "
                f"({self.n_outside} outside the encoder record, {self.n_gap} across encoder gaps), "
                f"{self.n_points} points")
