"""Writing rosbag2 output bags: atomically, and the ``/iabc/points`` clouds from byte templates.

Every bag is written by a rosbags ``Writer`` on a temporary sibling directory that is renamed
into place at the end and removed on any exception (KeyboardInterrupt included), so an
interrupted run never leaves an output bag (:func:`atomic_bag_writer`).

An ``/iabc/points`` message is ``encapsulation + stamp + middle(frame, height, width) + data
+ is_dense``: the middle part (frame id, shape, the three PointFields, point_step, row_step,
data length) depends only on the frame id and the shape, so :class:`XyzCloudEncoder` builds
it once per shape (from :func:`iabc_ros.io.cdr.encode_xyz_cloud`) instead of a rosbags
message object + ``serialize_cdr`` per cloud — the same bytes (``test/io/test_bagwrite.py``
compares them with rosbags' serialisation). :func:`write_many` hands a batch of messages to
rosbags' sqlite3 storage with one ``executemany`` (and keeps the writer's counts and time
range as ``Writer.write`` does); mcap and message compression go through ``Writer.write``.
"""

from __future__ import annotations

import os
import shutil
import struct
import tempfile
from contextlib import contextmanager
from itertools import repeat
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from ..core.errors import BagError
from .cdr import encode_xyz_cloud
from .rostypes import POINTCLOUD2, typestore

__all__ = ["STORAGES", "atomic_bag_writer", "XyzCloudEncoder", "write_many", "PointsBagWriter"]

STORAGES = ("sqlite3", "mcap")
_COMPRESSIONS = (None, "message", "file", "storage")
_STAMP = struct.Struct("<iI")
_ENCAPSULATION = b"\x00\x01\x00\x00"


def _storage_plugin(storage: str) -> Any:
    from rosbags.rosbag2 import StoragePlugin  # rosbags, imported when a bag is written

    if storage not in STORAGES:
        raise BagError(f"unknown storage {storage!r}; use one of {', '.join(STORAGES)}")
    return StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP


@contextmanager
def atomic_bag_writer(path: str | Path, storage: str, compression: str | None,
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


class XyzCloudEncoder:
    """Serialised ``/iabc/points`` PointCloud2 (x, y, z float32 metres, little-endian) from
    templates: the bytes rosbags' ``serialize_cdr`` gives for the same cloud."""

    def __init__(self, frame_id: str) -> None:
        self.frame_id = str(frame_id)
        self._mid: dict[tuple[int, int], bytes] = {}

    def middle(self, height: int, width: int) -> bytes:
        """Everything between the stamp and the data (cached per shape)."""
        key = (int(height), int(width))
        mid = self._mid.get(key)
        if mid is None:
            ref = encode_xyz_cloud(0, self.frame_id, key[0], key[1],
                                   np.zeros((key[0] * key[1], 3), np.float32))
            mid = self._mid[key] = ref[12:len(ref) - 1 - 12 * key[0] * key[1]]
        return mid

    def encode(self, stamp_ns: int, height: int, width: int, data: Any, dense: bool) -> bytes:
        """``data``: the (height*width, 3) little-endian float32 values as bytes / a buffer."""
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        return b"".join((_ENCAPSULATION, _STAMP.pack(sec, nsec), self.middle(height, width), data,
                         b"\x01" if dense else b"\x00"))

    def encode_block(self, stamps: np.ndarray, heights: np.ndarray, widths: np.ndarray,
                     xyz: np.ndarray, starts: np.ndarray, dense: np.ndarray) -> list[bytes]:
        """The messages of consecutive clouds ``xyz[starts[i]:starts[i + 1]]`` (float32)."""
        flat = np.ascontiguousarray(xyz, dtype="<f4").reshape(-1)
        buf = memoryview(flat).cast("B") if flat.size else b""
        out = []
        for i in range(len(stamps)):
            a, b = int(starts[i]) * 12, int(starts[i + 1]) * 12
            out.append(self.encode(int(stamps[i]), int(heights[i]), int(widths[i]), buf[a:b],
                                   bool(dense[i])))
        return out


def write_many(writer: Any, conn: Any, stamps: Sequence[int], blobs: Sequence[Any]) -> None:
    """``writer.write(conn, t, b)`` for every pair, batched where the storage allows it."""
    from rosbags.rosbag2.enums import CompressionMode

    st = writer.storage
    if (len(stamps) and type(st).__name__ == "Sqlite3Writer" and conn in writer.connections
            and writer.compression_mode != CompressionMode.MESSAGE):
        st.cursor.executemany("INSERT INTO messages (topic_id, timestamp, data) VALUES(?, ?, ?)",
                              zip(repeat(conn.id), (int(t) for t in stamps), blobs))
        writer.counts[conn.id] += len(stamps)
        writer.min_timestamp = min(int(min(stamps)), writer.min_timestamp)
        writer.max_timestamp = max(int(max(stamps)), writer.max_timestamp)
        return
    for t, b in zip(stamps, blobs):
        writer.write(conn, int(t), b)


class PointsBagWriter:
    """An output bag of ``/iabc/points`` clouds, written atomically in batches.

    ``with PointsBagWriter(path, ...) as w: w.write(stamps, blobs)`` (messages made by
    :class:`XyzCloudEncoder`, e.g. in worker processes) or ``w.write_block(...)``; the bag
    appears under ``path`` when the block ends without an exception.
    """

    def __init__(self, path: str | Path, *, topic: str = "/iabc/points",
                 frame_id: str = "workpiece", storage: str = "sqlite3",
                 compression: str | None = None, overwrite: bool = False) -> None:
        self.path = Path(path)
        self.topic = topic
        self.encoder = XyzCloudEncoder(frame_id)
        self._args = (storage, compression, overwrite)
        self._cm = None
        self.writer = self.conn = None
        self.n_messages = 0

    def __enter__(self) -> "PointsBagWriter":
        self._cm = atomic_bag_writer(self.path, *self._args)
        self.writer = self._cm.__enter__()
        try:
            self.conn = self.writer.add_connection(self.topic, POINTCLOUD2, typestore=typestore())
        except BaseException as exc:
            self._cm.__exit__(type(exc), exc, exc.__traceback__)
            raise
        return self

    def __exit__(self, *exc: Any) -> bool | None:
        cm, self._cm = self._cm, None
        return cm.__exit__(*exc)

    def write(self, stamps: Sequence[int], blobs: Sequence[Any]) -> None:
        write_many(self.writer, self.conn, stamps, blobs)
        self.n_messages += len(blobs)

    def write_block(self, stamps: np.ndarray, heights: np.ndarray, widths: np.ndarray,
                    xyz: np.ndarray, starts: np.ndarray, dense: np.ndarray) -> None:
        """Consecutive clouds ``xyz[starts[i]:starts[i + 1]]`` (see ``encode_block``)."""
        self.write([int(s) for s in stamps],
                   self.encoder.encode_block(stamps, heights, widths, xyz, starts, dense))
