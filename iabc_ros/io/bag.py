"""rosbag2 input/output with ``rosbags`` (sqlite3 and mcap, no ROS runtime needed).

The bag side is SI (metres, REP 103); the library side is millimetres. The conversion
happens here, once: :func:`read_cell_bag` returns a :class:`~iabc_ros.core.types.Scan` and an
:class:`~iabc_ros.core.types.EncoderTrack` in mm, :func:`write_cell_bag` takes them in mm.

Header stamps (not bag receive times) are used for both topics.

rosbags quirks handled here:
- Messages serialised by rclpy / rmw_fastrtps (i.e. every bag recorded with
  ``ros2 bag record``) may carry more than 3 bytes of trailing alignment padding, e.g. a
  JointState with empty velocity/effort gets 8 extra bytes. ``Typestore.deserialize_cdr``
  rejects those with "CDR message size mismatch". JointState is therefore decoded by the
  small CDR parser :func:`decode_joint_state_cdr` (always), and PointCloud2 falls back to
  rosbags' generated deserialiser without the trailing-size check.
- ``rosbags.rosbag2.Writer`` needs ``version=`` and refuses existing paths; writes go to a
  temporary sibling directory that is renamed into place at the end (atomic).
"""

from __future__ import annotations

import functools
import os
import shutil
import struct
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import BagError, CloudError, IabcError, SyncError
from .cdr import decode_joint_state_cdr
from .joints import AxisMapper, check_axis_names
from .units import check_axis_units, check_profile_units
from .cloud import (
    build_cloud_fields_xyz32,
    ns_to_stamp,
    parse_profile,
    parse_xyz,
    stamp_to_ns,
    xyz_cloud_kwargs,
)
from ..core.sync import validate_encoders
from ..core.types import EncoderTrack, Scan

__all__ = [
    "POINTCLOUD2",
    "JOINTSTATE",
    "BagReport",
    "read_cell_bag",
    "write_cell_bag",
    "write_points_bag",
    "read_points_bag",
    "bag_topics",
]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
JOINTSTATE = "sensor_msgs/msg/JointState"
_STORAGES = ("sqlite3", "mcap")
_COMPRESSIONS = (None, "message", "file", "storage")

ProgressFn = Callable[[int, int], None]


@functools.cache
def _typestore() -> Any:
    """The pinned ROS 2 Jazzy typestore (built once)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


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


def _deserialize_cloud(raw: bytes | memoryview) -> Any:
    """Deserialise a PointCloud2, tolerating the trailing padding rmw may add."""
    from rosbags.serde import SerdeError

    ts = _typestore()
    try:
        return ts.deserialize_cdr(raw, POINTCLOUD2)
    except SerdeError as exc:
        if "size mismatch" not in str(exc):
            raise BagError(f"cannot deserialise PointCloud2: {exc}") from None
    msgdef = ts.get_msgdef(POINTCLOUD2)
    func = msgdef.deserialize_cdr_le if raw[1] else msgdef.deserialize_cdr_be
    try:
        return func(memoryview(raw)[4:], 0, msgdef.cls, ts)[0]
    except (struct.error, ValueError, UnicodeDecodeError) as exc:
        raise BagError(f"cannot deserialise PointCloud2: {exc}") from None


# --------------------------------------------------------------------------- opening


def _storage_id(path: Path) -> str:
    if path.is_dir():
        import yaml

        try:
            meta = yaml.safe_load((path / "metadata.yaml").read_text())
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


class _Accum:
    """Per-message arrays of the profile and encoder topics, joined at the end."""

    def __init__(self, axis_names: Sequence[str]) -> None:
        self.axis_names = tuple(axis_names)
        self.x: list[np.ndarray] = []
        self.z: list[np.ndarray] = []
        self.pixel: list[np.ndarray] = []
        self.count: list[int] = []
        self.stamp: list[int] = []
        self.height: list[int] = []
        self.width: list[int] = []
        self.frames: dict[str, None] = {}
        self.n_invalid = 0
        self.enc_stamp: list[int] = []
        self.enc_pos: list[np.ndarray] = []
        self.mapper: AxisMapper | None = None


def _read_one(src: Path, acc: _Accum, profile_topic: str, encoder_topic: str,
              report: BagReport, progress: ProgressFn | None, done: list[int],
              total: int) -> tuple[int, int]:
    """Read one storage source into acc; returns (profile, encoder) message counts."""
    n_prof = n_enc = 0
    with _open_reader(src) as reader:
        conns = [c for c in reader.connections if c.topic in (profile_topic, encoder_topic)]
        for c in conns:
            want = POINTCLOUD2 if c.topic == profile_topic else JOINTSTATE
            if c.msgtype != want:
                raise BagError(f"topic {c.topic} in {src} has type {c.msgtype}, expected {want}")
        if not conns:
            return 0, 0
        enc_start = len(acc.enc_stamp)
        try:
            for conn, _t, raw in reader.messages(connections=conns):
                if conn.topic == profile_topic:
                    try:
                        prof = parse_profile(_deserialize_cloud(raw))
                    except CloudError as exc:
                        raise CloudError(f"profile {n_prof} on {profile_topic} in {src}: {exc}"
                                         ) from None
                    acc.x.append(prof.x_m)
                    acc.z.append(prof.z_m)
                    acc.pixel.append(prof.pixel)
                    acc.count.append(prof.n_points)
                    acc.stamp.append(prof.stamp_ns)
                    acc.height.append(prof.height)
                    acc.width.append(prof.width)
                    acc.frames[prof.frame_id] = None
                    acc.n_invalid += prof.n_invalid
                    n_prof += 1
                else:
                    js = decode_joint_state_cdr(raw)
                    if acc.mapper is None:
                        acc.mapper = AxisMapper(acc.axis_names, topic=encoder_topic)
                    idx = acc.mapper.index(js.name)
                    acc.mapper.check_count(js.name, js.position)
                    acc.enc_stamp.append(js.stamp_ns)
                    acc.enc_pos.append(js.position[idx])
                    n_enc += 1
                done[0] += 1
                if progress is not None and done[0] % 1000 == 0:
                    progress(done[0], total)
        except IabcError:
            raise
        except Exception as exc:  # storage-level read errors
            raise BagError(f"cannot read messages of {src}: {exc}") from None
    # encoder order is checked per bag, in recorded order
    if n_enc:
        track = EncoderTrack(np.array(acc.enc_stamp[enc_start:], np.int64),
                             np.array(acc.enc_pos[enc_start:]))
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


def read_cell_bag(
    paths: str | Path | Sequence[str | Path],
    profile_topic: str = "/lds/profile",
    encoder_topic: str = "/axes/joint_states",
    axis_names: Sequence[str] = ("x", "y", "z"),
    time_offset_s: float = 0.0,
    progress: ProgressFn | None = None,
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
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    bag_paths = [Path(p) for p in paths]
    if not bag_paths:
        raise BagError("no bag given")
    axis_names = check_axis_names(axis_names)
    offset_ns = int(round(float(time_offset_s) * 1e9))

    report = BagReport()
    sources: list[Path] = []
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
            sources.append(src)
            report.storage_ids.append(_storage_id(src))
        report.paths.append(str(p))
    names = ", ".join(str(p) for p in bag_paths)
    if total_messages == 0:
        raise BagError(f"empty bag: {names} contains no messages")
    for topic, what, msgtype in ((profile_topic, "profile", POINTCLOUD2),
                                 (encoder_topic, "encoder", JOINTSTATE)):
        if topic not in report.topics:
            raise BagError(
                f"{what} topic {topic} is not in {names}; topics: {_topics_text(report.topics)}"
            )
        if wrong := sorted(types[topic] - {msgtype}):
            raise BagError(f"{what} topic {topic} has type {', '.join(wrong)}, expected "
                           f"{msgtype}")
        if counts.get(topic, 0) == 0:
            raise BagError(f"{what} topic {topic} has no messages in {names}")

    acc = _Accum(axis_names)
    done = [0]
    want = counts[profile_topic] + counts[encoder_topic]
    for src in sources:
        n_prof, n_enc = _read_one(src, acc, profile_topic, encoder_topic, report, progress,
                                  done, want)
        report.n_profiles += n_prof
        report.n_encoder_messages += n_enc
    if progress is not None:
        progress(done[0], want)

    # ---- profiles
    count = np.array(acc.count, dtype=np.int64)
    report.n_empty_profiles = int(np.count_nonzero(count == 0))
    report.n_invalid_points = int(acc.n_invalid)
    report.profile_frame_ids = list(acc.frames)
    if report.n_profiles == 0:
        raise BagError(f"no messages on the profile topic {profile_topic} in {names}")
    if int(count.sum()) == 0:
        raise BagError(
            f"no valid points: all {report.n_profiles} profiles on {profile_topic} are empty "
            "or NaN/Inf"
        )
    x_s = np.concatenate(acc.x)
    acc.x.clear()
    z_s = np.concatenate(acc.z)
    acc.z.clear()
    pixel = np.concatenate(acc.pixel)
    acc.pixel.clear()
    check_profile_units(x_s, z_s, profile_topic)
    np.multiply(x_s, 1000.0, out=x_s)
    np.multiply(z_s, 1000.0, out=z_s)
    stamps = np.array(acc.stamp, dtype=np.int64)
    if stamps.shape[0] > 1 and not np.any(stamps):
        raise BagError(f"all header stamps on {profile_topic} are zero; the driver does not "
                       "stamp its profiles")
    stamps = stamps + offset_ns
    offsets = np.zeros(count.shape[0] + 1, dtype=np.int64)
    np.cumsum(count, out=offsets[1:])
    scan = Scan(stamps, offsets, x_s, z_s, pixel, np.array(acc.height, np.int32),
                np.array(acc.width, np.int32),
                frame_id=report.profile_frame_ids[0] if report.profile_frame_ids else "lds")
    if np.any(np.diff(stamps) < 0):
        scan = scan.sorted_by_stamp()
        report.notes.append("profiles were not in stamp order; sorted by header stamp")
    report.n_points = scan.n_points
    if len(report.profile_frame_ids) > 1:
        report.notes.append(
            f"profiles have several frame ids: {', '.join(report.profile_frame_ids)}")

    # ---- encoders
    if report.n_encoder_messages == 0:
        raise BagError(f"no messages on the encoder topic {encoder_topic} in {names}")
    enc_stamp = np.array(acc.enc_stamp, dtype=np.int64)
    track = EncoderTrack(enc_stamp, np.array(acc.enc_pos, dtype=np.float64))
    track = _finite_track(track)  # counted per bag in _read_one
    if len(track) == 0:
        raise BagError(f"no finite axis positions on {encoder_topic}")
    check_axis_units(track.position, encoder_topic)
    if len(sources) > 1:  # join bags in time order, then check across bag boundaries
        order = np.argsort(track.stamp_ns, kind="stable")
        track = EncoderTrack(track.stamp_ns[order], track.position[order])
    n_before = len(track)
    try:
        track = validate_encoders(track)
    except SyncError as exc:
        raise SyncError(f"{encoder_topic}: {exc}") from None
    report.n_encoder_duplicates = n_before - len(track)
    track.position *= 1000.0
    report.n_encoder_samples = len(track)
    return scan, track, report


# --------------------------------------------------------------------------- writing


def _storage_plugin(storage: str) -> Any:
    from rosbags.rosbag2 import StoragePlugin

    if storage not in _STORAGES:
        raise BagError(f"unknown storage {storage!r}; use one of {', '.join(_STORAGES)}")
    return StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP


@contextmanager
def _atomic_writer(path: str | Path, storage: str, compression: str | None,
                   overwrite: bool) -> Iterator[Any]:
    """A rosbags Writer on a temp sibling directory, moved to ``path`` on success."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, Writer

    path = Path(path)
    plugin = _storage_plugin(storage)
    if compression not in _COMPRESSIONS:
        raise BagError(f"unknown compression {compression!r}; use None, 'message', 'file' "
                       "or 'storage' (mcap only)")
    if compression == "storage" and storage != "mcap":
        raise BagError("compression 'storage' needs the mcap storage")
    if path.exists() and not overwrite:
        raise BagError(f"{path} exists; refusing to overwrite (overwrite=True to replace)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        writer = Writer(tmpdir / path.name, version=9, storage_plugin=plugin)
        if compression is not None:
            writer.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
        with writer:
            yield writer
        if path.exists():  # overwrite: move the old one aside first
            old = tmpdir / ".old"
            os.replace(path, old)
        os.replace(tmpdir / path.name, path)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)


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
    with _atomic_writer(path, storage, compression, overwrite) as writer:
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
) -> int:
    """Write compensated clouds as the compensation node publishes them.

    Args:
        path: bag directory to create.
        stamps_ns: one int ns stamp per cloud (the input profile's stamp).
        clouds: (height, width, xyz) with xyz (H*W, 3) metres, NaN where invalid.
        topic, frame_id: output topic and header frame.
        storage, compression, overwrite: as in :func:`write_cell_bag`.

    Returns:
        number of messages written.

    Raises:
        BagError: path exists, stamps and clouds disagree in number.
    """
    ts = _typestore()
    n = 0
    stamp_iter = iter(stamps_ns)
    with _atomic_writer(path, storage, compression, overwrite) as writer:
        conn = writer.add_connection(topic, POINTCLOUD2, typestore=ts)
        for h, w, xyz in clouds:
            try:
                stamp = int(next(stamp_iter))
            except StopIteration:
                raise BagError("write_points_bag: fewer stamps than clouds") from None
            writer.write(conn, stamp, _cloud_raw(stamp, frame_id, int(h), int(w), xyz))
            n += 1
        if next(stamp_iter, None) is not None:
            raise BagError("write_points_bag: more stamps than clouds")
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
