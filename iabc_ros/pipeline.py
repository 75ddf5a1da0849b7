"""The offline/online pipeline shared by the CLI and the nodes (ROS-free).

bags / live buffers → :class:`CellPoints` (synchronised points, mm) → calibration or
compensation → output clouds (metres) in the layout of the input profiles.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from .bagio import BagReport, read_cell_bag
from .errors import CalibrationError, SyncError
from .sync import SyncResult, tool_positions
from .types import EncoderTrack, Scan

__all__ = [
    "CellPoints",
    "synchronise",
    "load_cell_points",
    "output_clouds",
    "DEFAULT_MAX_ENCODER_GAP_S",
]

#: Largest allowed gap between the two encoder samples bracketing a profile stamp, s.
DEFAULT_MAX_ENCODER_GAP_S = 0.02


@dataclass
class CellPoints:
    """Synchronised measurement points of the profiles whose pose could be interpolated.

    Attributes:
        scan: the profiles kept (pose known), points in the sensor frame (mm).
        tool_position: (N, 3) p_T of each point's profile, mm.
        profile_position: (P, 3) p_T of each kept profile, mm.
        n_profiles_in: profiles before synchronisation.
        n_outside, n_gap: profiles dropped (outside the encoder record / across a gap).
    """

    scan: Scan
    tool_position: np.ndarray
    profile_position: np.ndarray
    n_profiles_in: int
    n_outside: int
    n_gap: int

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


def synchronise(scan: Scan, encoders: EncoderTrack, *, time_offset_s: float = 0.0,
                max_encoder_gap_s: float = DEFAULT_MAX_ENCODER_GAP_S) -> CellPoints:
    """Interpolate the tool position of every profile; drop (and count) the rest.

    ``time_offset_s`` is added to each profile stamp for the pose lookup only; the
    profile's own stamp is kept (the output clouds carry the input stamps).
    """
    sync: SyncResult = tool_positions(scan.stamp_ns, encoders, offset_s=time_offset_s,
                                      max_gap_s=max_encoder_gap_s)
    kept = scan.select_profiles(sync.ok)
    prof_pos = sync.position[sync.ok]
    tool = np.repeat(prof_pos, np.diff(kept.offsets), axis=0)
    return CellPoints(kept, tool, prof_pos, scan.n_profiles, int(sync.n_outside), int(sync.n_gap))


def load_cell_points(
    bags: str | Path | Sequence[str | Path],
    *,
    profile_topic: str = "/lds/profile",
    encoder_topic: str = "/axes/joint_states",
    axis_names: Sequence[str] = ("x", "y", "z"),
    time_offset_s: float = 0.0,
    max_encoder_gap_s: float = DEFAULT_MAX_ENCODER_GAP_S,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[CellPoints, BagReport]:
    """Read bags and synchronise: the common first step of calibrate/compensate/verify."""
    scan, encoders, report = read_cell_bag(bags, profile_topic=profile_topic,
                                           encoder_topic=encoder_topic, axis_names=axis_names,
                                           time_offset_s=0.0, progress=progress)
    pts = synchronise(scan, encoders, time_offset_s=time_offset_s,
                      max_encoder_gap_s=max_encoder_gap_s)
    if pts.scan.n_profiles == 0:
        raise SyncError(
            f"no profile overlaps the encoder record ({pts.n_outside} outside, {pts.n_gap} in gaps "
            f"> {max_encoder_gap_s:g} s); check the encoder topic, the clocks and --time-offset"
        )
    if pts.n_points == 0:
        raise CalibrationError("the synchronised profiles contain no valid point")
    return pts, report


def output_clouds(scan: Scan, points_mm: np.ndarray) -> Iterator[tuple[int, int, int, np.ndarray]]:
    """Per-profile output clouds in the input layout.

    Args:
        scan: the profiles (their stamps, height × width and the pixel of every point).
        points_mm: (N, 3) output points in mm, NaN rows for dropped points.
    Yields:
        (stamp_ns, height, width, xyz (height*width, 3) float32 metres, NaN where invalid).
    """
    pts_m = (np.asarray(points_mm, dtype=np.float64) * 1e-3).astype(np.float32)
    for i in range(scan.n_profiles):
        h, w = int(scan.height[i]), int(scan.width[i])
        out = np.full((h * w, 3), np.nan, dtype=np.float32)
        a, b = scan.offsets[i], scan.offsets[i + 1]
        out[scan.pixel[a:b]] = pts_m[a:b]
        yield int(scan.stamp_ns[i]), h, w, out
