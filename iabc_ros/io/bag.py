"""rosbag2 input/output with ``rosbags`` (sqlite3 and mcap, no ROS runtime needed).

The bag side is SI (metres, REP 103); the library side is millimetres. The conversion
happens here, once: :func:`read_cell_bag` returns a :class:`~iabc_ros.core.types.Scan` and an
:class:`~iabc_ros.core.types.EncoderTrack` in mm, :func:`write_cell_bag` takes them in mm.

Header stamps (not bag receive times) are used for both topics.

Messages are parsed in batches (:mod:`iabc_ros.io.bagread`): the first message of a layout
goes through the reference path (rosbags' deserialiser, :func:`~iabc_ros.io.cloud.parse_profile`,
the tolerant JointState decoder, with every check), the rest of that layout is read from
its bytes with a few NumPy calls per batch — the same arrays, report and errors as the
reference path (``fast=False``), bit for bit. :class:`CellBagReader` is
:func:`read_cell_bag` in steps, for readers that keep the points elsewhere (the streaming
replay spools them to disk). Output clouds are written from byte templates in batches
(:mod:`iabc_ros.io.bagwrite`).

rosbags quirks handled here:
- Messages serialised by rclpy / rmw_fastrtps (i.e. every bag recorded with
  ``ros2 bag record``) may carry more than 3 bytes of trailing alignment padding, e.g. a
  JointState with empty velocity/effort gets 8 extra bytes. ``Typestore.deserialize_cdr``
  rejects those with "CDR message size mismatch". JointState is therefore decoded by the
  small CDR parser :func:`iabc_ros.io.cdr.decode_joint_state_cdr` (always), and PointCloud2 falls back to
  rosbags' generated deserialiser without the trailing-size check.
- ``rosbags.rosbag2.Writer`` needs ``version=`` and refuses existing paths; writes go to a
  temporary sibling directory that is renamed into place at the end (atomic).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import BagError, CloudError, IabcError, SyncError
from ..core.sync import validate_encoders
from ..core.types import EncoderTrack, Scan
from ..core import yamlio
from .bagread import EncoderBatcher, ProfileBatcher
from .bagwrite import PointsBagWriter, atomic_bag_writer
from .cloud import (
    build_cloud_fields_xyz32,
    ns_to_stamp,
    parse_xyz,
    stamp_to_ns,
    xyz_cloud_kwargs,
)
from .joints import AxisMapper, check_axis_names
from .rostypes import JOINTSTATE, POINTCLOUD2
from .rostypes import deserialize_cloud as _deserialize_cloud
from .rostypes import typestore as _typestore
from .units import check_axis_units, check_profile_units

__all__ = [
    "POINTCLOUD2",
    "JOINTSTATE",
    "BagReport",
    "CellAccumulator",
    "CellBagReader",
    "read_cell_bag",
    "write_cell_bag",
    "write_points_bag",
    "read_points_bag",
    "bag_topics",
]

ProgressFn = Callable[[int, int], None]


# --------------------------------------------------------------------------- report


@dataclass
class BagReport:
    """What :func:`read_cell_bag` found, for messages to users.

    Attributes:
        paths: the bags read.
        storage_ids: storage plugin of each bag ('sqlite3' or 'mcap').
        topics: topic -> message type, over all bags.
        n_profiles: profile messages read (including empty ones).
        n_empty_profiles: profiles with no valid point (height*width == 0 or all invalid).
        n_points: valid points kept.
        n_invalid_points: points dropped because x or z was NaN/±Inf.
        n_encoder_messages: JointState messages read.
        n_encoder_samples: encoder samples kept (after dropping duplicates / non-finite).
        n_encoder_duplicates: repeated stamps with identical positions removed.
        n_encoder_nonfinite: samples dropped because an axis position was NaN/±Inf.
        profile_frame_ids: distinct header.frame_id values seen on the profile topic.
        notes: anything else worth telling the user.
    """

    paths: list[str] = field(default_factory=list)
    storage_ids: list[str] = field(default_factory=list)
    topics: dict[str, str] = field(default_factory=dict)
    n_profiles: int = 0
    n_empty_profiles: int = 0
    n_points: int = 0
    n_invalid_points: int = 0
    n_encoder_messages: int = 0
    n_encoder_samples: int = 0
    n_encoder_duplicates: int = 0
    n_encoder_nonfinite: int = 0
    profile_frame_ids: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """One line for logs / the CLI."""
        return (
            f"{len(self.paths)} bag(s) [{', '.join(sorted(set(self.storage_ids)))}]: "
            f"{self.n_profiles} profiles ({self.n_empty_profiles} empty), "
            f"{self.n_points} points ({self.n_invalid_points} invalid dropped), "
            f"{self.n_encoder_samples} encoder samples "
            f"({self.n_encoder_duplicates} duplicates, {self.n_encoder_nonfinite} non-finite "
            "dropped)"
        )


# --------------------------------------------------------------------------- opening


def _storage_id(path: Path) -> str:
    if path.is_dir():
        try:
            meta = yamlio.safe_load((path / "metadata.yaml").read_text())
            return str(meta["rosbag2_bagfile_information"]["storage_identifier"])
        except Exception:  # the reader reports the real problem
            return "unknown"
    return {".mcap": "mcap", ".db3": "sqlite3"}.get(path.suffix, "unknown")


def _bag_sources(path: Path) -> list[Path]:
    """What to hand to rosbags for one user-given bag path."""
    if not path.exists():
        raise BagError(f"bag not found: {path}")
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return [path]
        files = sorted(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
        if not files:
            raise BagError(f"not a rosbag2: {path} has no metadata.yaml and no .mcap/.db3 file")
        return files
    if path.suffix not in (".mcap", ".db3"):
        raise BagError(
            f"not a rosbag2: {path} (expected a bag directory with metadata.yaml, "
            "a .mcap or a .db3 file)"
        )
    return [path]


@contextmanager
def _open_reader(path: Path) -> Iterator[Any]:
    from rosbags.rosbag2 import Reader

    try:
        reader = Reader(path)
        reader.open()
    except BagError:
        raise
    except Exception as exc:  # ReaderError, sqlite3/mcap errors, yaml errors, ...
        raise BagError(f"cannot open bag {path}: {exc}") from None
    try:
        yield reader
    finally:
        reader.close()


def bag_topics(path: str | Path) -> dict[str, str]:
    """topic -> message type of one bag (directory, .mcap or .db3)."""
    out: dict[str, str] = {}
    for src in _bag_sources(Path(path)):
        with _open_reader(src) as reader:
            out.update({c.topic: c.msgtype for c in reader.connections})
    return out


def _topics_text(topics: dict[str, str]) -> str:
    if not topics:
        return "none"
    return ", ".join(f"{t} ({m})" for t, m in sorted(topics.items()))


# --------------------------------------------------------------------------- reading


class CellAccumulator:
    """The sink of :func:`read_cell_bag` (:class:`iabc_ros.io.bagread.CellSink`): every
    array in lists, joined at the end. Subclasses keep the points elsewhere
    (:meth:`keep_points`); the per-profile metadata and the encoder samples stay here."""

    def __init__(self) -> None:
        self.x: list[np.ndarray] = []
        self.z: list[np.ndarray] = []
        self.pixel: list[np.ndarray] = []
        self.count: list[int] = []
        self.stamp: list[int] = []
        self.height: list[int] = []
        self.width: list[int] = []
        self.frames: dict[str, None] = {}
        self.n_invalid = 0
        self.enc_stamp: list[np.ndarray] = []
        self.enc_pos: list[np.ndarray] = []

    def keep_points(self, x_m: np.ndarray, z_m: np.ndarray, pixel: np.ndarray) -> None:
        self.x.append(x_m)
        self.z.append(z_m)
        self.pixel.append(pixel)

    def profiles(self, x_m, z_m, pixel, counts, stamps, heights, widths, frames,
                 n_invalid) -> None:
        self.keep_points(x_m, z_m, pixel)
        self.count += counts
        self.stamp += stamps
        self.height += heights
        self.width += widths
        for f in frames:
            self.frames[f] = None
        self.n_invalid += int(n_invalid)

    def encoders(self, stamps: np.ndarray, positions: np.ndarray) -> None:
        self.enc_stamp.append(stamps)
        self.enc_pos.append(positions)

    def encoder_track(self, start: int = 0) -> EncoderTrack:
        """The samples of the encoder batches ``start:`` (metres, in reading order)."""
        st = self.enc_stamp[start:]
        if not st:
            return EncoderTrack(np.zeros(0, np.int64), np.zeros((0, 3)))
        return EncoderTrack(np.concatenate(st).astype(np.int64, copy=False),
                            np.concatenate(self.enc_pos[start:]).astype(np.float64, copy=False))


def _read_one(src: Path, sink: CellAccumulator, mapper: AxisMapper, profile_topic: str,
              encoder_topic: str, report: BagReport, progress: ProgressFn | None,
              done: list[int], total: int, fast: bool = True) -> tuple[int, int]:
    """Read one storage source into sink; returns (profile, encoder) message counts."""
    n_prof = n_enc = 0
    with _open_reader(src) as reader:
        conns = [c for c in reader.connections if c.topic in (profile_topic, encoder_topic)]
        for c in conns:
            want = POINTCLOUD2 if c.topic == profile_topic else JOINTSTATE
            if c.msgtype != want:
                raise BagError(f"topic {c.topic} in {src} has type {c.msgtype}, expected {want}")
        if not conns:
            return 0, 0
        enc_start = len(sink.enc_stamp)
        prof_ids = {c.id for c in conns if c.topic == profile_topic}
        profiles = ProfileBatcher(sink, fast=fast)
        encoders = EncoderBatcher(sink, mapper, fast=fast)
        try:
            for conn, _t, raw in reader.messages(connections=conns):
                if conn.id in prof_ids:
                    try:
                        profiles.add(raw)
                    except CloudError as exc:
                        raise CloudError(f"profile {n_prof} on {profile_topic} in {src}: {exc}"
                                         ) from None
                    n_prof += 1
                else:
                    encoders.add(raw)
                    n_enc += 1
                done[0] += 1
                if progress is not None and done[0] % 1000 == 0:
                    progress(done[0], total)
            profiles.flush()
            encoders.flush()
        except IabcError:
            raise
        except Exception as exc:  # storage-level read errors
            raise BagError(f"cannot read messages of {src}: {exc}") from None
    # encoder order is checked per bag, in recorded order
    if n_enc:
        track = sink.encoder_track(enc_start)
        if n_enc > 1 and not np.any(track.stamp_ns):
            raise BagError(f"all header stamps on {encoder_topic} in {src} are zero; the "
                           "encoder driver does not stamp its JointState messages")
        try:
            validate_encoders(_finite_track(track, report))
        except SyncError as exc:
            raise SyncError(f"{encoder_topic} in {src}: {exc}") from None
    return n_prof, n_enc


def _finite_track(track: EncoderTrack, report: BagReport | None = None) -> EncoderTrack:
    """Drop samples with a non-finite axis position (counted in report)."""
    good = np.isfinite(track.position).all(axis=1)
    if good.all():
        return track
    if report is not None:
        report.n_encoder_nonfinite += int(np.count_nonzero(~good))
    return EncoderTrack(track.stamp_ns[good], track.position[good])


class CellBagReader:
    """:func:`read_cell_bag` in steps (same checks, same order, same messages).

    The constructor checks the bags (they exist, open, hold the two topics with their types
    and some messages); :meth:`read` parses every message into a sink
    (:class:`CellAccumulator` or a subclass); :meth:`profile_counts`, :meth:`profile_stamps`,
    :meth:`note_profiles` and :meth:`encoder_track` are the checks and conversions after
    reading that need no point (the units check of the points is
    :func:`iabc_ros.io.units.check_profile_units`).
    """

    def __init__(self, paths: str | Path | Sequence[str | Path], profile_topic: str,
                 encoder_topic: str, axis_names: Sequence[str]) -> None:
        if isinstance(paths, (str, os.PathLike)):
            paths = [paths]
        bag_paths = [Path(p) for p in paths]
        if not bag_paths:
            raise BagError("no bag given")
        self.axis_names = check_axis_names(axis_names)
        self.profile_topic, self.encoder_topic = profile_topic, encoder_topic
        report = self.report = BagReport()
        self.sources: list[Path] = []
        counts: dict[str, int] = {}
        types: dict[str, set[str]] = {}
        total_messages = 0
        for p in bag_paths:
            srcs = _bag_sources(p)
            if srcs != [p]:
                report.notes.append(f"{p} has no metadata.yaml; read its storage files directly")
            for src in srcs:
                with _open_reader(src) as reader:
                    for c in reader.connections:
                        report.topics.setdefault(c.topic, c.msgtype)
                        types.setdefault(c.topic, set()).add(c.msgtype)
                        counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
                    total_messages += reader.message_count
                self.sources.append(src)
                report.storage_ids.append(_storage_id(src))
            report.paths.append(str(p))
        names = self.names = ", ".join(str(p) for p in bag_paths)
        if total_messages == 0:
            raise BagError(f"empty bag: {names} contains no messages")
        for topic, what, msgtype in ((profile_topic, "profile", POINTCLOUD2),
                                     (encoder_topic, "encoder", JOINTSTATE)):
            if topic not in report.topics:
                raise BagError(f"{what} topic {topic} is not in {names}; topics: "
                               f"{_topics_text(report.topics)}")
            if wrong := sorted(types[topic] - {msgtype}):
                raise BagError(f"{what} topic {topic} has type {', '.join(wrong)}, expected "
                               f"{msgtype}")
            if counts.get(topic, 0) == 0:
                raise BagError(f"{what} topic {topic} has no messages in {names}")
        #: messages on the two topics (what the progress counts)
        self.n_messages = counts[profile_topic] + counts[encoder_topic]
        self.n_profile_messages = counts[profile_topic]

    def read(self, sink: CellAccumulator, progress: ProgressFn | None = None,
             fast: bool = True) -> None:
        """Parse every message of the two topics into ``sink``."""
        mapper = AxisMapper(self.axis_names, topic=self.encoder_topic)
        done = [0]
        for src in self.sources:
            n_prof, n_enc = _read_one(src, sink, mapper, self.profile_topic, self.encoder_topic,
                                      self.report, progress, done, self.n_messages, fast)
            self.report.n_profiles += n_prof
            self.report.n_encoder_messages += n_enc
        if progress is not None:
            progress(done[0], self.n_messages)

    def profile_counts(self, sink: CellAccumulator) -> np.ndarray:
        """(P,) int64 valid points per profile; the report's profile counts. BagError if
        there is no profile or no valid point at all."""
        report = self.report
        count = np.array(sink.count, dtype=np.int64)
        report.n_empty_profiles = int(np.count_nonzero(count == 0))
        report.n_invalid_points = int(sink.n_invalid)
        report.profile_frame_ids = list(sink.frames)
        if report.n_profiles == 0:
            raise BagError(f"no messages on the profile topic {self.profile_topic} in "
                           f"{self.names}")
        if int(count.sum()) == 0:
            raise BagError(f"no valid points: all {report.n_profiles} profiles on "
                           f"{self.profile_topic} are empty or NaN/Inf")
        return count

    def profile_stamps(self, sink: CellAccumulator, time_offset_s: float = 0.0) -> np.ndarray:
        """(P,) int64 header stamps + the time offset, in reading order."""
        stamps = np.array(sink.stamp, dtype=np.int64)
        if stamps.shape[0] > 1 and not np.any(stamps):
            raise BagError(f"all header stamps on {self.profile_topic} are zero; the driver "
                           "does not stamp its profiles")
        return stamps + int(round(float(time_offset_s) * 1e9))

    def note_profiles(self, n_points: int, sorted_: bool) -> None:
        report = self.report
        if sorted_:
            report.notes.append("profiles were not in stamp order; sorted by header stamp")
        report.n_points = int(n_points)
        if len(report.profile_frame_ids) > 1:
            report.notes.append(
                f"profiles have several frame ids: {', '.join(report.profile_frame_ids)}")

    def encoder_track(self, sink: CellAccumulator) -> EncoderTrack:
        """The validated encoder track in mm (duplicates and non-finite samples dropped)."""
        report, topic = self.report, self.encoder_topic
        if report.n_encoder_messages == 0:
            raise BagError(f"no messages on the encoder topic {topic} in {self.names}")
        track = _finite_track(sink.encoder_track())  # counted per bag in _read_one
        if len(track) == 0:
            raise BagError(f"no finite axis positions on {topic}")
        check_axis_units(track.position, topic)
        if len(self.sources) > 1:  # join bags in time order, then check across bag boundaries
            order = np.argsort(track.stamp_ns, kind="stable")
            track = EncoderTrack(track.stamp_ns[order], track.position[order])
        n_before = len(track)
        try:
            track = validate_encoders(track)
        except SyncError as exc:
            raise SyncError(f"{topic}: {exc}") from None
        report.n_encoder_duplicates = n_before - len(track)
        track.position *= 1000.0
        report.n_encoder_samples = len(track)
        return track


def read_cell_bag(
    paths: str | Path | Sequence[str | Path],
    profile_topic: str = "/lds/profile",
    encoder_topic: str = "/axes/joint_states",
    axis_names: Sequence[str] = ("x", "y", "z"),
    time_offset_s: float = 0.0,
    progress: ProgressFn | None = None,
    *,
    fast: bool = True,
) -> tuple[Scan, EncoderTrack, BagReport]:
    """Read laser profiles and axis encoders from one or more rosbag2 bags.

    Args:
        paths: bag directories (with metadata.yaml) or single .mcap / .db3 files.
        profile_topic: PointCloud2 topic in the sensor frame, metres.
        encoder_topic: JointState topic, positions in metres.
        axis_names: the joint names of the X, Y, Z axes (any order in the message, other
            joints ignored).
        time_offset_s: added to every profile header stamp (drivers that stamp on receipt).
        progress: optional ``progress(messages_done, messages_total)``, every 1000 messages.
        fast: parse same-layout messages in batches (the default); False sends every
            message through rosbags and :func:`~iabc_ros.io.cloud.parse_profile` (the
            reference path; the same result).

    Returns:
        (scan, encoders, report): Scan in mm with profiles sorted by stamp; EncoderTrack
        in mm with strictly increasing stamps (exact duplicates removed).

    Raises:
        BagError: missing / unreadable bag, no messages, topic missing or of the wrong
            type, unknown or duplicate axis name, no valid point at all.
        CloudError: a malformed PointCloud2.
        SyncError: encoder stamps going backwards or conflicting repeats.
        InputUnitsError: millimetres on a metre topic.
    """
    bags = CellBagReader(paths, profile_topic, encoder_topic, axis_names)
    sink = CellAccumulator()
    bags.read(sink, progress, fast=fast)

    # ---- profiles
    count = bags.profile_counts(sink)
    x_s = np.concatenate(sink.x)
    sink.x.clear()
    z_s = np.concatenate(sink.z)
    sink.z.clear()
    pixel = np.concatenate(sink.pixel)
    sink.pixel.clear()
    check_profile_units(x_s, z_s, profile_topic)
    np.multiply(x_s, 1000.0, out=x_s)
    np.multiply(z_s, 1000.0, out=z_s)
    stamps = bags.profile_stamps(sink, time_offset_s)
    offsets = np.zeros(count.shape[0] + 1, dtype=np.int64)
    np.cumsum(count, out=offsets[1:])
    frames = bags.report.profile_frame_ids
    scan = Scan(stamps, offsets, x_s, z_s, pixel, np.array(sink.height, np.int32),
                np.array(sink.width, np.int32), frame_id=frames[0] if frames else "lds")
    unsorted = bool(np.any(np.diff(stamps) < 0))
    if unsorted:
        scan = scan.sorted_by_stamp()
    bags.note_profiles(scan.n_points, unsorted)

    # ---- encoders
    track = bags.encoder_track(sink)
    return scan, track, bags.report


# --------------------------------------------------------------------------- writing


def _header(stamp_ns: int, frame_id: str) -> Any:
    t = _typestore().types
    sec, nanosec = ns_to_stamp(stamp_ns)
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec,
                                                                           nanosec=nanosec),
                                    frame_id=frame_id)


def _cloud_raw(stamp_ns: int, frame_id: str, height: int, width: int,
               xyz_m: np.ndarray) -> memoryview:
    ts = _typestore()
    kw = xyz_cloud_kwargs(height, width, xyz_m)
    kw["data"] = np.frombuffer(kw["data"], dtype=np.uint8)
    fields = build_cloud_fields_xyz32(ts.types["sensor_msgs/msg/PointField"])
    msg = ts.types[POINTCLOUD2](header=_header(stamp_ns, frame_id), fields=fields, **kw)
    return ts.serialize_cdr(msg, POINTCLOUD2)


def write_cell_bag(
    path: str | Path,
    scan: Scan,
    encoders: EncoderTrack,
    *,
    storage: str = "sqlite3",
    profile_topic: str = "/lds/profile",
    encoder_topic: str = "/axes/joint_states",
    axis_names: Sequence[str] = ("x", "y", "z"),
    frame_id: str | None = None,
    compression: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a scan and its encoder track as a rosbag2 in the topic layouts of DESIGN §2.

    Profiles become organised PointCloud2 (height x width from the Scan, fields x, y, z
    float32 metres, y = 0, NaN where a pixel is absent from the Scan); encoders become
    JointState (name = axis_names, position in metres, empty velocity/effort). The log
    time of every message is its header stamp; messages are written in stamp order.

    Args:
        path: bag directory to create.
        scan: profiles, mm.
        encoders: axis samples, mm.
        storage: 'sqlite3' or 'mcap'.
        frame_id: profile header frame id; None uses ``scan.frame_id``.
        compression: None, 'message', 'file' (zstd), or 'storage' (mcap chunks).
        overwrite: replace an existing ``path``.

    Returns:
        the bag path.

    Raises:
        BagError: path exists (and not overwrite), bad storage / compression.
    """
    ts = _typestore()
    frame = scan.frame_id if frame_id is None else frame_id
    names = [str(a) for a in axis_names]
    if len(names) != 3 or len(set(names)) != 3:
        raise BagError(f"axis_names must be 3 different joints, got {names}")
    js_cls = ts.types[JOINTSTATE]
    empty = np.zeros(0, np.float64)
    n_p = scan.n_profiles
    order = np.argsort(np.concatenate([scan.stamp_ns, encoders.stamp_ns]), kind="stable")
    with atomic_bag_writer(path, storage, compression, overwrite) as writer:
        c_prof = writer.add_connection(profile_topic, POINTCLOUD2, typestore=ts)
        c_enc = writer.add_connection(encoder_topic, JOINTSTATE, typestore=ts)
        for k in order:
            if k < n_p:
                h, w = int(scan.height[k]), int(scan.width[k])
                a, b = int(scan.offsets[k]), int(scan.offsets[k + 1])
                xyz = np.full((h * w, 3), np.nan, dtype=np.float32)
                pix = scan.pixel[a:b]
                xyz[pix, 0] = scan.x_s[a:b] * 1e-3
                xyz[pix, 1] = 0.0
                xyz[pix, 2] = scan.z_s[a:b] * 1e-3
                stamp = int(scan.stamp_ns[k])
                writer.write(c_prof, stamp, _cloud_raw(stamp, frame, h, w, xyz))
            else:
                j = k - n_p
                stamp = int(encoders.stamp_ns[j])
                msg = js_cls(header=_header(stamp, ""), name=names,
                             position=encoders.position[j] * 1e-3, velocity=empty,
                             effort=empty)
                writer.write(c_enc, stamp, ts.serialize_cdr(msg, JOINTSTATE))
    return Path(path)


def write_points_bag(
    path: str | Path,
    stamps_ns: Iterable[int],
    clouds: Iterable[tuple[int, int, np.ndarray]],
    *,
    topic: str = "/iabc/points",
    frame_id: str = "workpiece",
    storage: str = "sqlite3",
    compression: str | None = None,
    overwrite: bool = False,
    batch: int = 512,
) -> int:
    """Write compensated clouds as the compensation node publishes them.

    The messages are built from byte templates and written in batches
    (:class:`~iabc_ros.io.bagwrite.PointsBagWriter`): the bytes rosbags' serialiser gives.

    Args:
        path: bag directory to create.
        stamps_ns: one int ns stamp per cloud (the input profile's stamp).
        clouds: (height, width, xyz) with xyz (H*W, 3) metres, NaN where invalid.
        topic, frame_id: output topic and header frame.
        storage, compression, overwrite: as in :func:`write_cell_bag`.
        batch: messages handed to the storage at a time.

    Returns:
        number of messages written.

    Raises:
        BagError: path exists, stamps and clouds disagree in number.
        CloudError: a cloud whose xyz is not (height*width, 3).
    """
    n = 0
    stamp_iter = iter(stamps_ns)
    with PointsBagWriter(path, topic=topic, frame_id=frame_id, storage=storage,
                         compression=compression, overwrite=overwrite) as out:
        enc = out.encoder
        ts: list[int] = []
        bs: list[bytes] = []
        for h, w, xyz in clouds:
            try:
                stamp = int(next(stamp_iter))
            except StopIteration:
                raise BagError("write_points_bag: fewer stamps than clouds") from None
            h, w = int(h), int(w)
            arr = np.asarray(xyz)
            if arr.ndim != 2 or arr.shape[0] != h * w:
                raise CloudError(f"xyz has {arr.shape[0] if arr.ndim else 0} rows, "
                                 f"cloud is {h}x{w}")
            if arr.shape[1] != 3:
                raise CloudError(f"xyz points must have shape (N, 3), got {arr.shape}")
            f32 = np.ascontiguousarray(arr, dtype="<f4").reshape(-1)
            ts.append(stamp)
            bs.append(enc.encode(stamp, h, w, memoryview(f32).cast("B") if f32.size else b"",
                                 bool(np.isfinite(arr).all())))
            n += 1
            if len(ts) >= batch:
                out.write(ts, bs)
                ts, bs = [], []
        if next(stamp_iter, None) is not None:
            raise BagError("write_points_bag: more stamps than clouds")
        out.write(ts, bs)
    return n


def read_points_bag(path: str | Path,
                    topic: str = "/iabc/points") -> list[tuple[int, int, int, np.ndarray]]:
    """Read every cloud of a points topic, keeping invalid points.

    Returns:
        list of (stamp_ns, height, width, xyz) with xyz (H*W, 3) float64 metres incl. NaN,
        in log-time order (what a replay publishes; :func:`write_points_bag` logs each
        cloud at its stamp).

    Raises:
        BagError: missing bag, topic missing or not PointCloud2.
        CloudError: a malformed cloud or one without x, y, z.
    """
    out: list[tuple[int, int, int, np.ndarray]] = []
    found = False
    topics: dict[str, str] = {}
    for src in _bag_sources(Path(path)):
        with _open_reader(src) as reader:
            topics.update({c.topic: c.msgtype for c in reader.connections})
            conns = [c for c in reader.connections if c.topic == topic]
            for c in conns:
                if c.msgtype != POINTCLOUD2:
                    raise BagError(f"topic {topic} has type {c.msgtype}, expected {POINTCLOUD2}")
            if not conns:
                continue
            found = True
            for _c, _t, raw in reader.messages(connections=conns):
                msg = _deserialize_cloud(raw)
                out.append((stamp_to_ns(msg.header.stamp), int(msg.height), int(msg.width),
                            parse_xyz(msg)))
    if not found:
        raise BagError(f"topic {topic} is not in {path}; topics: {_topics_text(topics)}")
    return out
