"""Output bags from byte templates (iabc_ros.io.bagwrite): the messages are rosbags'
serialisation of the same clouds, byte for byte, and the bag is written atomically."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures_replay import bag_diff

from iabc_ros.core.errors import BagError, CloudError
from iabc_ros.io.bag import _cloud_raw, read_points_bag, write_points_bag
from iabc_ros.io.bagwrite import PointsBagWriter, XyzCloudEncoder, atomic_bag_writer
from iabc_ros.io.rostypes import POINTCLOUD2, typestore


def reference_points_bag(path, stamps, clouds, *, frame_id, storage, topic="/iabc/points"):
    """The writer as it was: a rosbags message object and serialize_cdr per cloud."""
    with atomic_bag_writer(path, storage, None, False) as w:
        conn = w.add_connection(topic, POINTCLOUD2, typestore=typestore())
        for s, (h, wd, xyz) in zip(stamps, clouds):
            w.write(conn, int(s), _cloud_raw(int(s), frame_id, h, wd, xyz))


def _clouds(seed=2, negative=False):
    rng = np.random.default_rng(seed)
    clouds, stamps = [], []
    for k, (h, w) in enumerate([(1, 800), (1, 3), (2, 5), (0, 0), (1, 800), (1, 1), (3, 7)]):
        xyz = rng.normal(size=(h * w, 3)).astype(np.float32 if k % 2 else np.float64)
        if h * w > 2:
            xyz[1] = np.nan
        clouds.append((h, w, xyz))
        stamps.append(1_700_000_000_000_000_000 + k * 1_000_003 - (5 if k == 3 else 0))
    if negative:                      # a negative stamp: floor division of the seconds
        stamps[2] = -1_500_000_001
    return stamps, clouds


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
@pytest.mark.parametrize("frame_id", ["workpiece", "w", "abcd", "abcdefg"])
def test_template_writer_writes_rosbags_bytes(tmp_path, storage, frame_id):
    stamps, clouds = _clouds(negative=storage == "sqlite3")   # mcap: unsigned log times
    reference_points_bag(tmp_path / "ref", stamps, clouds, frame_id=frame_id, storage=storage)
    n = write_points_bag(tmp_path / "new", stamps, clouds, storage=storage, frame_id=frame_id,
                         batch=3)
    assert n == len(clouds)
    assert bag_diff(tmp_path / "ref", tmp_path / "new") is None
    meta = [(p / "metadata.yaml").read_text() for p in (tmp_path / "ref", tmp_path / "new")]
    assert meta[0].replace("ref", "new") == meta[1]
    got = read_points_bag(tmp_path / "new")
    assert [g[:3] for g in got] == sorted((s, h, w) for s, (h, w, _) in zip(stamps, clouds))


def test_encode_block_equals_one_message_per_cloud():
    rng = np.random.default_rng(3)
    enc = XyzCloudEncoder("workpiece")
    shapes = [(1, 5), (0, 0), (2, 3)]
    sizes = [h * w for h, w in shapes]
    starts = np.concatenate([[0], np.cumsum(sizes)])
    xyz = rng.normal(size=(starts[-1], 3)).astype(np.float32)
    xyz[2] = np.nan
    stamps = np.array([10, 20, 30])
    dense = np.array([False, True, True])
    block = enc.encode_block(stamps, [s[0] for s in shapes], [s[1] for s in shapes], xyz, starts,
                             dense)
    for i, (h, w) in enumerate(shapes):
        c = xyz[starts[i]:starts[i + 1]]
        assert block[i] == bytes(_cloud_raw(int(stamps[i]), "workpiece", h, w, c))


def test_points_writer_is_atomic(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        with PointsBagWriter(out, storage="sqlite3") as w:
            w.write([1], [XyzCloudEncoder("workpiece").encode(1, 0, 0, b"", True)])
            raise KeyboardInterrupt
    assert not out.exists() and list(tmp_path.iterdir()) == []
    with PointsBagWriter(out, storage="mcap") as w:
        pass
    with pytest.raises(BagError, match="exists"):
        PointsBagWriter(out).__enter__()
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_bad_clouds_are_refused_as_before(tmp_path):
    with pytest.raises(CloudError, match="rows"):
        write_points_bag(tmp_path / "a", [1], [(1, 4, np.zeros((3, 3)))])
    with pytest.raises(CloudError, match=r"shape \(N, 3\)"):
        write_points_bag(tmp_path / "b", [1], [(1, 4, np.zeros((4, 2)))])
    with pytest.raises(BagError, match="fewer stamps"):
        write_points_bag(tmp_path / "c", [], [(1, 1, np.zeros((1, 3)))])
    with pytest.raises(BagError, match="more stamps"):
        write_points_bag(tmp_path / "d", [1, 2], [(1, 1, np.zeros((1, 3)))])
    assert list(tmp_path.iterdir()) == []
