"""Tool position at profile stamps (iabc_ros.core.sync)."""

from __future__ import annotations

import numpy as np
import pytest

from iabc_ros.core.errors import SyncError
from iabc_ros.core.sync import interpolate_bracketed as interpolate_positions
from iabc_ros.core.sync import tool_positions, validate_encoders
from iabc_ros.core.types import EncoderTrack

EPOCH = 1_700_000_000_000_000_000  # a realistic absolute stamp (ns); float64 of it loses µs
MS = 1_000_000


def linear(t_ns: np.ndarray) -> np.ndarray:
    """10 mm/s along a 3-D direction, starting at (100, 200, 50) mm."""
    t = (np.asarray(t_ns, np.int64) - EPOCH).astype(np.float64) * 1e-9
    d = np.array([0.6, -0.8, 0.0]) * 10.0
    return np.array([100.0, 200.0, 50.0]) + t[:, None] * d


def arc(t_ns: np.ndarray, r: float = 12.5, v: float = 10.0) -> np.ndarray:
    """Circular arc of radius r mm in the XY plane at v mm/s."""
    t = (np.asarray(t_ns, np.int64) - EPOCH).astype(np.float64) * 1e-9
    phi = v / r * t
    return np.column_stack([300 + r * np.cos(phi), 40 + r * np.sin(phi), np.full_like(t, 7.0)])


def encoders(motion, n: int = 3001, period_ns: int = MS, start: int = EPOCH) -> EncoderTrack:
    t = start + np.arange(n, dtype=np.int64) * period_ns
    return EncoderTrack(t, motion(t))


def off_grid_stamps(n: int = 2500, start: int = EPOCH + 137_913) -> np.ndarray:
    """Profiles at ~833 Hz, never on the 1 kHz encoder grid."""
    return start + np.arange(n, dtype=np.int64) * 1_200_017


@pytest.mark.parametrize("motion,tol", [(linear, 1e-9), (arc, 2e-6)])
def test_interpolation_within_0p1_micrometre(motion, tol):
    enc = encoders(motion)
    stamps = off_grid_stamps()
    assert np.all(((stamps - EPOCH) % MS) != 0)
    res = tool_positions(stamps, enc)
    assert res.ok.all() and res.n_outside == 0 and res.n_gap == 0
    err = np.abs(res.position - motion(stamps)).max()
    assert err < 1e-4  # the contract: 0.1 µm
    # linear interpolation: exact for linear motion, v²Δt²/(8R) = 1e-6 mm on the arc;
    # nearest-sample would be off by up to v·Δt/2 = 5e-3 mm
    assert err < tol


def test_profiles_in_gaps_are_dropped_and_counted():
    enc = encoders(linear)
    keep = np.ones(len(enc), bool)
    keep[1000:1050] = False  # 51 ms hole between samples 999 and 1050
    enc = EncoderTrack(enc.stamp_ns[keep], enc.position[keep])
    stamps = off_grid_stamps()
    res = tool_positions(stamps, enc, max_gap_s=0.01)
    t_rel = stamps - EPOCH
    in_gap = (t_rel > 999 * MS) & (t_rel < 1050 * MS)
    assert res.n_gap == int(in_gap.sum()) > 0
    np.testing.assert_array_equal(res.ok, ~in_gap)
    assert np.isnan(res.position[in_gap]).all()
    assert np.abs(res.position[~in_gap] - linear(stamps[~in_gap])).max() < 1e-9
    # a larger allowed gap interpolates across the hole (linear motion: still exact)
    res2 = tool_positions(stamps, enc, max_gap_s=0.06)
    assert res2.n_gap == 0 and res2.ok.all()
    assert np.abs(res2.position - linear(stamps)).max() < 1e-9


def test_profiles_outside_the_record_are_dropped_and_counted():
    enc = encoders(linear, n=1001)
    stamps = np.array([EPOCH - 1, EPOCH, EPOCH + 500 * MS + 3, EPOCH + 1000 * MS,
                       EPOCH + 1000 * MS + 1, EPOCH - 10**12])
    res = tool_positions(stamps, enc)
    np.testing.assert_array_equal(res.ok, [False, True, True, True, False, False])
    assert res.n_outside == 3 and res.n_gap == 0 and res.n_dropped == 3 and res.n_ok == 3
    assert np.isnan(res.position[~res.ok]).all()
    np.testing.assert_allclose(res.position[res.ok], linear(stamps[res.ok]), atol=1e-9)


def test_offset_is_added_to_profile_stamps():
    enc = encoders(linear)
    stamps = off_grid_stamps(100)
    res = tool_positions(stamps, enc, offset_s=0.0025)
    assert np.abs(res.position - linear(stamps + 2_500_000)).max() < 1e-9
    # without the offset the position differs by v * 2.5 ms = 0.025 mm
    assert np.abs(tool_positions(stamps, enc).position - res.position).max() > 0.02
    # negative offset pushing the first profiles before the record
    res = tool_positions(np.array([EPOCH + 1 * MS]), enc, offset_s=-0.002)
    assert res.n_outside == 1 and not res.ok[0]


def test_stamp_on_a_sample_next_to_a_gap_is_exact():
    t = EPOCH + np.array([0, MS, 100 * MS], np.int64)
    enc = EncoderTrack(t, linear(t))
    res = tool_positions(t, enc, max_gap_s=0.01)
    assert res.ok.all()
    np.testing.assert_array_equal(res.position, linear(t))


def test_empty_and_single_sample_tracks():
    stamps = np.array([EPOCH, EPOCH + 5])
    res = tool_positions(stamps, EncoderTrack(np.zeros(0, np.int64), np.zeros((0, 3))))
    assert res.n_outside == 2 and not res.ok.any()
    one = EncoderTrack(np.array([EPOCH]), np.array([[1.0, 2.0, 3.0]]))
    res = tool_positions(stamps, one)
    np.testing.assert_array_equal(res.ok, [True, False])
    np.testing.assert_array_equal(res.position[0], [1.0, 2.0, 3.0])


def test_tool_positions_refuses_unsorted_encoders():
    enc = EncoderTrack(np.array([EPOCH, EPOCH + 2, EPOCH + 1]), np.zeros((3, 3)))
    with pytest.raises(SyncError, match="not strictly increasing"):
        tool_positions(np.array([EPOCH]), enc)


def test_validate_removes_identical_repeats():
    t = EPOCH + np.array([0, MS, MS, 2 * MS, 2 * MS, 2 * MS, 3 * MS])
    p = np.repeat(np.arange(7.0)[:, None], 3, axis=1)
    p[2] = p[1]
    p[4] = p[5] = p[3]
    out = validate_encoders(EncoderTrack(t, p))
    np.testing.assert_array_equal(out.stamp_ns, EPOCH + np.arange(4) * MS)
    np.testing.assert_array_equal(out.position[:, 0], [0, 1, 3, 6])
    clean = encoders(linear, n=5)
    assert validate_encoders(clean) is clean


def test_validate_rejects_backwards_stamps():
    t = EPOCH + np.array([0, MS, 2 * MS, MS + 500_000, 3 * MS])
    with pytest.raises(SyncError,
                       match=r"go backwards at sample 3: 1700000000\.001500000 s after "
                             r"1700000000\.002000000 s"):
        validate_encoders(EncoderTrack(t, np.zeros((5, 3))))


def test_validate_rejects_conflicting_repeats():
    t = EPOCH + np.array([0, MS, MS])
    p = np.zeros((3, 3))
    p[2, 1] = 0.5
    with pytest.raises(SyncError, match=r"share the stamp 1700000000\.001000000 s with "
                                        "different positions"):
        validate_encoders(EncoderTrack(t, p))


def test_interpolation_equals_tool_positions():
    rng = np.random.default_rng(0)
    te_ns = np.cumsum(rng.integers(500_000, 3_000_000, 200)).astype(np.int64) + 10**18
    te_ns[50:] += 50_000_000  # a gap
    pos = rng.normal(size=(200, 3))
    tp_ns = np.sort(rng.integers(te_ns[0] - 10**7, te_ns[-1] + 10**7, 500)).astype(np.int64)
    tp_ns[:5] = te_ns[100:105]  # exactly on samples
    for off in (0.0, 0.0012345):
        ref = tool_positions(tp_ns, EncoderTrack(te_ns, pos), offset_s=off, max_gap_s=0.02)
        t0 = te_ns[0]
        got, ok, gap = interpolate_positions(
            (tp_ns - t0).astype(float) + off * 1e9, (te_ns - t0).astype(float), pos, 0.02e9)
        assert np.array_equal(ok, ref.ok)
        assert np.array_equal(got[ok], ref.position[ref.ok])  # bit for bit
        assert int(gap.sum()) == ref.n_gap
