"""Reading the rotary joint from a bag (io.rotary): the track, the axes' stamp checks, θ at the
profiles with the linear axes' interpolation, and the one-line refusals."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures_bags import EPOCH, JS, MS, joint_state, raw_bag

from iabc_ros.core.errors import InputUnitsError, SyncError
from iabc_ros.core.sync import tool_positions
from iabc_ros.core.types import EncoderTrack
from iabc_ros.io.rotary import (
    RotaryJointError,
    RotaryTrack,
    read_rotary_track,
    require_turning,
    rotary_at_profiles,
)

TOPIC = "/axes/joint_states"


def _bag(path, theta, stamps=None, names=("x", "y", "z", "c"), storage="sqlite3"):
    stamps = [EPOCH + k * MS for k in range(len(theta))] if stamps is None else stamps
    msgs = [(TOPIC, JS, EPOCH + k * MS, joint_state(int(t), names, [0.1, 0.2, 0.3, th][:len(names)]))
            for k, (t, th) in enumerate(zip(stamps, theta))]
    return raw_bag(path, msgs, storage=storage)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_reads_the_joint_in_radians(tmp_path, storage):
    th = np.linspace(0.0, 1.5, 40)
    bag = _bag(tmp_path / "b", th, storage=storage)
    tr = read_rotary_track(bag, "c", TOPIC)
    assert tr.joint == "c" and len(tr) == 40
    assert np.array_equal(tr.theta, th)
    assert np.array_equal(tr.stamp_ns, EPOCH + np.arange(40) * MS)
    # another joint order in the message, the same joint found by name
    bag2 = _bag(tmp_path / "b2", th, names=("c", "x", "y", "z"))
    msgs_pos0 = read_rotary_track(bag2, "c", TOPIC)
    assert np.allclose(msgs_pos0.theta, 0.1)  # "c" is first: it gets the first position


def test_missing_joint_one_line(tmp_path):
    bag = _bag(tmp_path / "b", np.zeros(5), names=("x", "y", "z"))
    with pytest.raises(RotaryJointError) as e:
        read_rotary_track(bag, "c", TOPIC)
    msg = str(e.value)
    assert "'c' is not among the JointState names" in msg and "'x', 'y', 'z'" in msg
    assert "\n" not in msg
    with pytest.raises(RotaryJointError, match="no rotary joint given"):
        read_rotary_track(bag, "", TOPIC)
    with pytest.raises(RotaryJointError, match="no JointState messages on /other"):
        read_rotary_track(bag, "c", "/other")


def test_constant_joint_refused(tmp_path):
    tr = read_rotary_track(_bag(tmp_path / "b", np.full(10, 0.25)), "c", TOPIC)
    with pytest.raises(RotaryJointError, match="constant.*never turned"):
        require_turning(tr)
    moving = read_rotary_track(_bag(tmp_path / "m", np.linspace(0, 1, 10)), "c", TOPIC)
    assert require_turning(moving) is moving


def test_degrees_refused(tmp_path):
    bag = _bag(tmp_path / "b", np.array([0.0, 90.0, 180.0, 270.0]))
    with pytest.raises(InputUnitsError, match="does not look like radians"):
        read_rotary_track(bag, "c", TOPIC)


def test_stamp_checks_like_the_axes(tmp_path):
    # non-finite samples dropped and counted, exact repeats removed
    th = [0.0, 0.1, np.nan, 0.3, 0.3]
    st = [EPOCH, EPOCH + MS, EPOCH + 2 * MS, EPOCH + 3 * MS, EPOCH + 3 * MS]
    tr = read_rotary_track(_bag(tmp_path / "a", th, st), "c", TOPIC)
    assert tr.n_nonfinite == 1 and tr.n_duplicates == 1
    assert np.array_equal(tr.theta, [0.0, 0.1, 0.3])
    # the same stamp with another angle, and stamps going backwards, are refused
    with pytest.raises(SyncError, match="share the stamp"):
        read_rotary_track(_bag(tmp_path / "b", [0.0, 0.1, 0.2], [EPOCH, EPOCH + MS, EPOCH + MS]),
                          "c", TOPIC)
    with pytest.raises(SyncError, match="backwards"):
        read_rotary_track(_bag(tmp_path / "c", [0.0, 0.1, 0.2], [EPOCH, EPOCH + 2 * MS, EPOCH + MS]),
                          "c", TOPIC)


def test_interpolation_is_the_axes():
    """θ at the profile stamps is what the linear axes' interpolation gives for the same
    samples (a joint at θ mm on all three axes), drops included."""
    rng = np.random.default_rng(0)
    t = EPOCH + np.cumsum(rng.integers(1 * MS, 3 * MS, 200)).astype(np.int64)
    t[120:] += 50 * MS  # a gap
    th = np.cumsum(rng.normal(0, 0.01, 200))
    tr = RotaryTrack(t, th, "c", TOPIC)
    prof = np.sort(rng.integers(t[0] - 10 * MS, t[-1] + 10 * MS, 500)).astype(np.int64)
    got, ok = rotary_at_profiles(prof, tr, offset_s=0.0015, max_gap_s=0.02)
    ref = tool_positions(prof, EncoderTrack(t, np.column_stack([th, th, th])), offset_s=0.0015,
                         max_gap_s=0.02)
    assert np.array_equal(ok, ref.ok)
    assert 0 < ok.sum() < ok.size and (~ok).sum() > ref.n_outside  # outside and in the gap
    assert np.array_equal(got[ok], ref.position[ok, 0])
    assert np.all(np.isnan(got[~ok]))
