"""Fuzzing the PointCloud2 parser and the nodes' CDR decoder with hypothesis (issue #7).

Arbitrary fields (names, offsets, datatypes, counts), steps, shapes, endianness and data
bytes: :func:`parse_profile` / :func:`parse_xyz` either return finite, shape-consistent
output that equals an independent struct-based decoding of the same bytes, or raise
:class:`CloudError` — never another exception. The raw CDR decoder of the nodes
(:func:`iabc_ros.io.cdr.decode_pointcloud2`) is fuzzed on arbitrary and on mutated
valid serialisations the same way.
"""

from __future__ import annotations

import struct
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from iabc_ros.core.errors import CloudError
from iabc_ros.io.cloud import ParsedProfile, parse_profile, parse_xyz

SETTINGS = dict(max_examples=400, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

NAMES = st.sampled_from(["x", "y", "z", "intensity", "rgb", "X", ""])
FIELD = st.builds(
    lambda name, offset, datatype, count: SimpleNamespace(name=name, offset=offset,
                                                          datatype=datatype, count=count),
    NAMES,
    st.one_of(st.integers(0, 40), st.integers(-8, -1), st.integers(2**31 - 4, 2**32 + 4)),
    st.one_of(st.integers(0, 9), st.integers(250, 256)),
    st.integers(0, 3),
)


@st.composite
def clouds(draw):
    """A duck-typed PointCloud2 with mostly plausible, sometimes absurd, layout values."""
    fields = draw(st.lists(FIELD, max_size=6))
    if draw(st.booleans()):  # make x and z present and plausible more often
        size = draw(st.sampled_from([4, 8]))
        dt = 7 if size == 4 else 8
        fields = [SimpleNamespace(name="x", offset=0, datatype=dt, count=1),
                  SimpleNamespace(name="z", offset=size + draw(st.integers(0, 5)),
                                  datatype=dt, count=1)] + fields[:2]
        fields = draw(st.permutations(fields))
    height = draw(st.one_of(st.integers(0, 4), st.integers(-2, -1), st.just(2**31)))
    width = draw(st.one_of(st.integers(0, 24), st.integers(-2, -1), st.just(2**31)))
    point_step = draw(st.one_of(st.integers(0, 32), st.integers(-4, -1), st.just(2**32 - 1)))
    hw = max(width, 0) * max(point_step, 0)
    row_step = draw(st.one_of(st.just(hw), st.integers(hw, hw + 9),
                              st.integers(max(hw - 9, 0), hw), st.integers(-3, 2**32)))
    needed = max(height, 0) * max(row_step, 0)
    n_data = draw(st.one_of(st.just(min(needed, 4096)),
                            st.integers(max(min(needed, 4096) - 12, 0), min(needed, 4096) + 12),
                            st.integers(0, 64)))
    data = draw(st.binary(min_size=n_data, max_size=n_data))
    container = draw(st.sampled_from(["bytes", "ndarray", "memoryview", "list"]))
    if container == "ndarray":
        data = np.frombuffer(data, np.uint8)
    elif container == "memoryview":
        data = memoryview(data)
    elif container == "list":
        data = list(data)
    stamp = SimpleNamespace(sec=draw(st.integers(-2**31, 2**31 - 1)),
                            nanosec=draw(st.integers(0, 10**9 - 1)))
    return SimpleNamespace(header=SimpleNamespace(stamp=stamp, frame_id="lds"),
                           height=height, width=width, fields=fields,
                           is_bigendian=draw(st.booleans()), point_step=point_step,
                           row_step=row_step, data=data, is_dense=False)


def reference_values(msg, name: str) -> np.ndarray:
    """Values of one float field, decoded point by point with struct (the oracle)."""
    f = [pf for pf in msg.fields if pf.name == name][0]
    fmt = (">" if msg.is_bigendian else "<") + ("f" if f.datatype == 7 else "d")
    buf = bytes(bytearray(msg.data))
    out = []
    for r in range(msg.height):
        for c in range(msg.width):
            out.append(struct.unpack_from(fmt, buf, r * msg.row_step + c * msg.point_step
                                          + f.offset)[0])
    return np.array(out, dtype=np.float64)


def check_profile(msg, prof: ParsedProfile) -> None:
    assert isinstance(prof, ParsedProfile)
    n = prof.n_points
    assert prof.height == msg.height >= 0 and prof.width == msg.width >= 0
    for a, dt in ((prof.x_m, np.float64), (prof.z_m, np.float64), (prof.pixel, np.int32)):
        assert a.dtype == dt and a.shape == (n,)
    assert np.isfinite(prof.x_m).all() and np.isfinite(prof.z_m).all()
    assert 0 <= n <= prof.height * prof.width and prof.n_invalid >= 0
    if n:
        assert prof.pixel[0] >= 0 and prof.pixel[-1] < prof.height * prof.width
        assert np.all(np.diff(prof.pixel) > 0)
    if prof.height * prof.width:
        x, z = reference_values(msg, "x"), reference_values(msg, "z")
        ok = np.isfinite(x) & np.isfinite(z)
        assert np.array_equal(np.flatnonzero(ok), prof.pixel)
        assert np.array_equal(x[ok], prof.x_m) and np.array_equal(z[ok], prof.z_m)


@settings(**SETTINGS)
@given(clouds())
def test_parse_profile_never_raises_anything_but_cloud_error(msg):
    try:
        prof = parse_profile(msg)
    except CloudError as exc:
        assert str(exc).startswith("PointCloud2"), exc
        return
    check_profile(msg, prof)


@settings(**SETTINGS)
@given(clouds())
def test_parse_xyz_never_raises_anything_but_cloud_error(msg):
    try:
        xyz = parse_xyz(msg)
    except CloudError:
        return
    n = msg.height * msg.width
    assert xyz.shape == (n, 3) and xyz.dtype == np.float64
    if n:
        for k, name in enumerate("xyz"):
            ref = reference_values(msg, name)
            assert np.array_equal(np.isnan(ref), np.isnan(xyz[:, k]))
            ok = ~np.isnan(ref)
            assert np.array_equal(ref[ok], xyz[ok, k])


# ------------------------------------------------------------------ the nodes' CDR path


def _valid_serialised(height: int, width: int, seed: int) -> bytes:
    from iabc_ros.io.cdr import encode_xyz_cloud

    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-0.01, 0.01, (height * width, 3)).astype(np.float32)
    if xyz.size:
        xyz[::3, 2] = np.nan
    return encode_xyz_cloud(1_700_000_000_000_000_000 + seed, "lds", height, width, xyz)


def apply_mutations(draw, raw: bytearray, max_mutations: int = 6) -> bytes:
    """1 … ``max_mutations`` random byte flips, cuts, insertions and u32 overwrites."""
    for _ in range(draw(st.integers(1, max_mutations))):
        kind = draw(st.sampled_from(["flip", "cut", "insert", "u32"]))
        if kind == "flip" and raw:
            i = draw(st.integers(0, len(raw) - 1))
            raw[i] = draw(st.integers(0, 255))
        elif kind == "cut":
            raw = raw[:draw(st.integers(0, len(raw)))]
        elif kind == "insert":
            i = draw(st.integers(0, len(raw)))
            raw[i:i] = draw(st.binary(max_size=8))
        elif kind == "u32" and len(raw) >= 8:
            i = draw(st.integers(4, len(raw) - 4)) & ~3
            raw[i:i + 4] = struct.pack("<I", draw(st.sampled_from(
                [0, 1, 3, 7, 8, 12, 255, 2**16, 2**31 - 1, 2**31, 2**32 - 1])))
    return bytes(raw)


@st.composite
def mutated(draw):
    raw = bytearray(_valid_serialised(draw(st.integers(0, 3)), draw(st.integers(0, 30)),
                                      draw(st.integers(0, 5))))
    return apply_mutations(draw, raw)


@settings(**SETTINGS)
@given(st.one_of(st.binary(max_size=300), mutated()))
def test_cdr_decode_then_parse_never_raises_anything_but_cloud_error(raw):
    from iabc_ros.io.cdr import decode_pointcloud2

    try:
        msg = decode_pointcloud2(raw)
        prof = parse_profile(msg)
    except CloudError:
        return
    assert isinstance(prof, ParsedProfile)
    assert np.isfinite(prof.x_m).all() and np.isfinite(prof.z_m).all()
    assert prof.x_m.shape == prof.z_m.shape == prof.pixel.shape
    assert prof.n_points <= prof.height * prof.width


def test_cdr_valid_round_trip_still_parses():
    from iabc_ros.io.cdr import decode_pointcloud2

    prof = parse_profile(decode_pointcloud2(_valid_serialised(2, 30, 1)))
    assert prof.height == 2 and prof.width == 30 and prof.n_points == 40


def _plain(height, width, point_step=12, row_step=None, data=b"", fields="xyz"):
    fs = [SimpleNamespace(name=n, offset=4 * i, datatype=7, count=1)
          for i, n in enumerate(fields)]
    return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=2),
                                                  frame_id="lds"),
                           height=height, width=width, fields=fs, is_bigendian=False,
                           point_step=point_step,
                           row_step=width * point_step if row_step is None else row_step,
                           data=data, is_dense=False)


def test_absurd_shapes_are_refused_before_any_allocation():
    """(found by the fuzzer: parse_xyz allocated height*width*3 doubles first)"""
    for h, w in ((2**31, 2**31), (1, 2**32 - 1), (2**20, 2**20)):
        with pytest.raises(CloudError):
            parse_xyz(_plain(h, w))
        with pytest.raises(CloudError):
            parse_profile(_plain(h, w))


def test_zero_size_cloud_is_refused_when_not_allowed():
    for h, w in ((0, 800), (1, 0), (0, 0)):
        assert parse_profile(_plain(h, w)).n_points == 0
        with pytest.raises(CloudError, match="no points"):
            parse_profile(_plain(h, w), allow_empty=False)
