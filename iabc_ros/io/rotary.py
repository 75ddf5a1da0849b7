"""The rotary table's joint in a JointState topic: its track (stamps, θ) and θ at the profiles.

The JointState that carries the X, Y, Z axes also carries the rotary axis as a joint
(DESIGN, "Rotary workpiece axis"); its name is the setting ``rotary_axis``, its position is
in radians, right-handed about the axis direction. :func:`read_rotary_track` reads that one
joint from rosbag2 files (rosbags' Reader and :func:`~iabc_ros.io.cdr.decode_joint_state_cdr`,
as :mod:`iabc_ros.io.bag` reads the axes), with the axes' stamp checks: header stamps, samples
with a non-finite position dropped and counted, exact repeats removed, stamps going backwards
or conflicting repeats refused (:func:`~iabc_ros.core.sync.validate_encoders`).
:func:`rotary_at_profiles` interpolates θ at the profile stamps with the linear axes'
interpolation (:func:`~iabc_ros.core.sync.interpolate_bracketed`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ..core.errors import BagError, IabcError, InputUnitsError, SyncError
from ..core.sync import (
    DEFAULT_MAX_ENCODER_GAP_S,
    interpolate_bracketed,
    validate_encoders,
)
from ..core.types import EncoderTrack
from .cdr import decode_joint_state_cdr

__all__ = ["RotaryTrack", "RotaryJointError", "read_rotary_track", "rotary_at_profiles",
           "check_rotary_units", "require_turning", "ROTARY_UNITS_LIMIT_RAD",
           "MIN_TURN_RAD"]

JOINTSTATE = "sensor_msgs/msg/JointState"
#: any |θ| above this (rad, ≈ 16 turns) means the joint is not in radians (degrees, counts)
ROTARY_UNITS_LIMIT_RAD = 100.0
#: a joint whose readings span less than this (rad) did not turn
MIN_TURN_RAD = 1e-6


class RotaryJointError(BagError):
    """The rotary joint is missing from the JointState, or cannot be used."""


@dataclass
class RotaryTrack:
    """Samples of the rotary joint.

    Attributes:
        stamp_ns: (M,) int64 header stamps, strictly increasing.
        theta: (M,) float64 joint positions, rad.
        joint: the joint's name; topic: the JointState topic.
        n_nonfinite: samples dropped for a NaN/±Inf position; n_duplicates: exact repeats
            removed.
    """

    stamp_ns: np.ndarray
    theta: np.ndarray
    joint: str = ""
    topic: str = ""
    n_nonfinite: int = 0
    n_duplicates: int = 0

    def __post_init__(self) -> None:
        self.stamp_ns = np.asarray(self.stamp_ns, dtype=np.int64).reshape(-1)
        self.theta = np.asarray(self.theta, dtype=np.float64).reshape(-1)
        if self.stamp_ns.shape != self.theta.shape:
            raise ValueError("RotaryTrack: stamps and angles disagree in length")

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    @property
    def span(self) -> float:
        """max θ − min θ over the record, rad."""
        return float(np.ptp(self.theta)) if len(self) else 0.0


def _sources(path: Path) -> list[Path]:
    if not path.exists():
        raise BagError(f"bag not found: {path}")
    if path.is_dir() and not (path / "metadata.yaml").exists():
        files = sorted(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
        if not files:
            raise BagError(f"not a rosbag2: {path} has no metadata.yaml and no .mcap/.db3 file")
        return files
    return [path]


@contextmanager
def _reader(path: Path) -> Iterator[Any]:
    from rosbags.rosbag2 import Reader  # deferred like io.bag: rosbags is only for bags

    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:  # ReaderError, storage errors
        raise BagError(f"cannot open bag {path}: {exc}") from None
    try:
        yield reader
    finally:
        reader.close()


def check_rotary_units(theta: np.ndarray, joint: str, topic: str) -> None:
    """InputUnitsError if any |θ| exceeds :data:`ROTARY_UNITS_LIMIT_RAD` (not radians)."""
    big = float(np.max(np.abs(theta))) if np.size(theta) else 0.0
    if big > ROTARY_UNITS_LIMIT_RAD:
        raise InputUnitsError(
            f"rotary joint '{joint}' on {topic} does not look like radians (|position| up to "
            f"{big:.4g}, more than {ROTARY_UNITS_LIMIT_RAD:g} rad); JointState positions of a "
            "rotary axis must be radians (REP 103): convert degrees with pi/180")


def read_rotary_track(paths: str | Path | Sequence[str | Path], joint: str,
                      encoder_topic: str = "/axes/joint_states") -> RotaryTrack:
    """The samples of one joint of the JointState topic of one or more bags.

    Args:
        paths: bag directories, .mcap or .db3 files (as :func:`iabc_ros.io.bag.read_cell_bag`).
        joint: the rotary joint's name (e.g. ``c``).
        encoder_topic: the JointState topic.
    Returns:
        :class:`RotaryTrack` (rad), stamps strictly increasing, bags joined in time order.
    Raises:
        RotaryJointError: no joint name, the topic or the joint missing, named twice in a
            message, a message without a position for it, no finite sample.
        SyncError: stamps going backwards within a bag, conflicting repeats.
        InputUnitsError: positions that are not radians.
    """
    if not joint:
        raise RotaryJointError("no rotary joint given (--rotary-axis NAME / rotary_axis)")
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    stamps: list[int] = []
    theta: list[float] = []
    n_msgs = 0
    names_seen: tuple[str, ...] = ()
    for p in paths:
        for src in _sources(Path(p)):
            start = len(stamps)
            with _reader(src) as reader:
                conns = [c for c in reader.connections if c.topic == encoder_topic]
                for c in conns:
                    if c.msgtype != JOINTSTATE:
                        raise RotaryJointError(f"topic {encoder_topic} in {src} has type "
                                               f"{c.msgtype}, expected {JOINTSTATE}")
                if not conns:
                    continue
                idx_cache: dict[tuple[str, ...], int] = {}
                try:
                    for _c, _t, raw in reader.messages(connections=conns):
                        js = decode_joint_state_cdr(raw)
                        key = tuple(js.name)
                        i = idx_cache.get(key)
                        if i is None:
                            hits = [k for k, n in enumerate(key) if n == joint]
                            if len(hits) > 1:
                                raise RotaryJointError(f"JointState on {encoder_topic} names the "
                                                       f"joint '{joint}' {len(hits)} times")
                            i = hits[0] if hits else -1
                            idx_cache[key] = i
                            names_seen = key
                        n_msgs += 1
                        if i < 0:
                            continue
                        if i >= len(js.position):
                            raise RotaryJointError(f"JointState on {encoder_topic} has "
                                                   f"{len(js.name)} names but {len(js.position)} "
                                                   "positions")
                        stamps.append(js.stamp_ns)
                        theta.append(float(js.position[i]))
                except IabcError:
                    raise
                except Exception as exc:  # storage-level read errors
                    raise BagError(f"cannot read messages of {src}: {exc}") from None
            if len(stamps) - start > 1:  # order checked per bag, in recorded order
                t = np.array(stamps[start:], np.int64)
                if np.any(np.diff(t) < 0):
                    i = int(np.flatnonzero(np.diff(t) < 0)[0])
                    raise SyncError(f"{encoder_topic} in {src}: rotary joint '{joint}' stamps go "
                                    f"backwards at sample {i + 1}")
    if n_msgs == 0:
        raise RotaryJointError(f"no JointState messages on {encoder_topic}")
    if not stamps:
        have = ", ".join(repr(n) for n in names_seen) or "none"
        raise RotaryJointError(f"rotary joint '{joint}' is not among the JointState names on "
                               f"{encoder_topic} (names: {have}); set --rotary-axis / rotary_axis")
    t = np.array(stamps, np.int64)
    th = np.array(theta, np.float64)
    good = np.isfinite(th)
    n_bad = int(np.count_nonzero(~good))
    t, th = t[good], th[good]
    if t.size == 0:
        raise RotaryJointError(f"no finite position of the rotary joint '{joint}' on {encoder_topic}")
    check_rotary_units(th, joint, encoder_topic)
    order = np.argsort(t, kind="stable")
    t, th = t[order], th[order]
    # the axes' stamp policy: exact repeats dropped, conflicting repeats refused
    packed = EncoderTrack(t, np.column_stack([th, np.zeros_like(th), np.zeros_like(th)]))
    try:
        clean = validate_encoders(packed)
    except SyncError as exc:
        raise SyncError(f"{encoder_topic}, rotary joint '{joint}': {exc}") from None
    return RotaryTrack(clean.stamp_ns, clean.position[:, 0].copy(), joint, encoder_topic,
                       n_nonfinite=n_bad, n_duplicates=len(packed) - len(clean))


def require_turning(track: RotaryTrack, min_turn_rad: float = MIN_TURN_RAD) -> RotaryTrack:
    """``track`` if the joint moved; RotaryJointError when its readings are constant."""
    if track.span < min_turn_rad:
        v = float(track.theta[0]) if len(track) else float("nan")
        raise RotaryJointError(
            f"rotary joint '{track.joint}' on {track.topic} is constant ({v:.6g} rad over "
            f"{len(track)} samples): the table never turned, or this is not the rotary axis")
    return track


def rotary_at_profiles(profile_stamp_ns: np.ndarray, track: RotaryTrack, *,
                       offset_s: float = 0.0,
                       max_gap_s: float = DEFAULT_MAX_ENCODER_GAP_S) -> tuple[np.ndarray, np.ndarray]:
    """θ at each profile stamp + offset_s: the linear axes' interpolation (same drop rules).

    Args:
        profile_stamp_ns: (P,) int64 profile stamps.
        track: the rotary joint's samples.
        offset_s: the profile time offset (as for the axes), s.
        max_gap_s: largest bracketing interval, s.
    Returns:
        (theta (P,) rad, NaN where not ok; ok (P,) bool).
    """
    stamps = np.asarray(profile_stamp_ns, dtype=np.int64).reshape(-1)
    if len(track) == 0:
        return np.full(stamps.shape[0], np.nan), np.zeros(stamps.shape[0], bool)
    t0 = track.stamp_ns[0]
    te = (track.stamp_ns - t0).astype(np.float64)
    tp = (stamps - t0).astype(np.float64) + float(offset_s) * 1e9
    pe = np.column_stack([track.theta, np.zeros((len(track), 2))])
    pos, ok, _gap = interpolate_bracketed(tp, te, pe, float(max_gap_s) * 1e9)
    return pos[:, 0], ok
