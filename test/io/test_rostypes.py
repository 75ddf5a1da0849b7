"""The small typestore (iabc_ros.io.rostypes) is the Jazzy store for the bags' five types:
the same field definitions, message definitions and hashes (what a bag's metadata records)."""

from __future__ import annotations

import subprocess
import sys

from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.stores import ros2_jazzy

from iabc_ros.io import rostypes


def test_field_definitions_are_jazzys():
    fd = rostypes.fielddefs()
    assert set(fd) == set(rostypes.TYPE_NAMES)
    for name in rostypes.TYPE_NAMES:
        assert fd[name] == ros2_jazzy.FIELDDEFS[name], name


def test_message_definitions_and_hashes_are_jazzys():
    full = get_typestore(Stores.ROS2_JAZZY)
    ts = rostypes.typestore()
    for name in rostypes.TYPE_NAMES:
        assert ts.generate_msgdef(name, ros_version=2) == full.generate_msgdef(name, ros_version=2)
        assert ts.hash_rihs01(name) == full.hash_rihs01(name)


def test_reading_a_bag_does_not_import_the_jazzy_store():
    code = ("import sys; from iabc_ros.io.bag import read_cell_bag; "
            "read_cell_bag('bags/big_sphere_pos1'); "
            "print('rosbags.typesys.stores.ros2_jazzy' in sys.modules)")
    import os
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
