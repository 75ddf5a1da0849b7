"""The first step of every job: recorded or captured data → synchronised :class:`CellPoints`.

One place for the checks that a job can start at all (no profile overlaps the encoder
record, no valid point), so ``iabc calibrate/compensate/verify`` and the calibration node
refuse the same data with the same one-line reason.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

from ..core.sync import DEFAULT_MAX_ENCODER_GAP_S, require_points, synchronise
from ..core.types import CellPoints
from ..io.bag import BagReport, read_cell_bag
from ..live.capture import EncoderStore, ProfileStore

__all__ = ["load_cell_points", "capture_cell_points"]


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
    return require_points(pts, max_encoder_gap_s), report


def capture_cell_points(profiles: ProfileStore, encoders: EncoderStore, *,
                        profile_topic: str = "/lds/profile",
                        encoder_topic: str = "/axes/joint_states", time_offset_s: float = 0.0,
                        max_encoder_gap_s: float = DEFAULT_MAX_ENCODER_GAP_S) -> CellPoints:
    """The calibration node's frozen capture → synchronised points, exactly as
    :func:`load_cell_points` gives them for the same messages in a bag.

    Raises:
        InputUnitsError: millimetres on a metre topic.
        SyncError / CalibrationError: nothing to calibrate on (one-line reason).
    """
    scan = profiles.to_scan(topic=profile_topic)
    track = encoders.to_track(topic=encoder_topic)
    pts = synchronise(scan, track, time_offset_s=time_offset_s,
                      max_encoder_gap_s=max_encoder_gap_s)
    return require_points(pts, max_encoder_gap_s, offset_hint="profile_time_offset")
