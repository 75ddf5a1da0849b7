"""A small simulated bag and its messages as the nodes parse them, shared by the live-stream,
spool and in-process node tests."""

from __future__ import annotations

import pytest

from iabc_ros.io.cdr import decode_joint_state_cdr
from iabc_ros.io.bag import (
    _deserialize_cloud,
    write_cell_bag,
)
from iabc_ros.io.cloud import parse_profile


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory):
    """A small simulated verification scan (big sphere) written as a rosbag2."""
    from iabc_ros.sim.scenarios import verification_scenarios

    scen = verification_scenarios(seed=3, names=["big_sphere_pos1"], n_pixels=64)[0]
    scan, enc, _truth = scen.run()
    path = tmp_path_factory.mktemp("online") / "big_sphere"
    write_cell_bag(path, scan, enc, storage="sqlite3")
    return path


def bag_messages(path):
    """(kind, payload) in log order, parsed as the nodes parse them."""
    from rosbags.rosbag2 import Reader

    out = []
    with Reader(path) as reader:
        for conn, _t, raw in reader.messages():
            if conn.topic == "/lds/profile":
                out.append(("profile", parse_profile(_deserialize_cloud(raw))))
            else:
                js = decode_joint_state_cdr(raw)
                out.append(("encoder", js))
    return out
