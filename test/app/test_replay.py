"""The streaming replay (iabc_ros.app.replay, app.scanplan, io.pointspool) writes what the
in-memory path writes — load the whole bag, compensate the whole scan, write — message for
message and byte for byte, whatever the windows, the workers and the spool."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures_replay import bag_diff, sim_bags, smooth_calibration  # noqa: F401 - sim_bags: a fixture

from iabc_ros.app.compensate import compensate_cell_points
from iabc_ros.app.inputs import load_cell_points
from iabc_ros.app.replay import ReplayOptions, compensate_bag, replay_points
from iabc_ros.app.scanplan import plan_scan, scan_normal_stats
from iabc_ros.compensation import normals as nm
from iabc_ros.compensation.normals import laser_emitter_positions, normals_organised
from iabc_ros.core.errors import IabcError
from iabc_ros.io.bag import write_points_bag
from iabc_ros.io.cloud import output_clouds


def in_memory(bag, cal, out, *, traditional=False, exact_model=False, storage="sqlite3",
              use_error_model=True):
    pts, _ = load_cell_points([bag], time_offset_s=cal.time_offset_s)
    P = compensate_cell_points(pts, cal, traditional=traditional, threads=2,
                               exact_model=exact_model, use_error_model=use_error_model)
    write_points_bag(out, pts.scan.stamp_ns,
                     ((h, w, xyz) for _, h, w, xyz in output_clouds(pts.scan, P)), storage=storage)
    return pts


def window_points_for(bag, profiles: int) -> int:
    """A window size of about ``profiles`` profiles of this bag."""
    pts, _ = load_cell_points([bag])
    return max(1, int(pts.n_points / pts.scan.n_profiles * profiles))


@pytest.mark.parametrize("key, profiles, workers, kw", [
    ("sqlite3", 1, 1, {}),                        # one profile per window: every one a seam
    ("sqlite3", 7, 2, {}),                        # forked workers
    ("mcap", 40, 1, {}),
    ("messy", 5, 1, {}),                          # sorted profiles, dropped ones, a gap
    ("sqlite3", 3, 1, {"traditional": True}),     # no normals
    ("sqlite3", 9, 1, {"use_error_model": False}),
    ("sqlite3", 6, 1, {"exact_model": True}),     # the model itself (the NumPy steps)
])
def test_streaming_equals_in_memory(sim_bags, tmp_path, key, profiles, workers, kw):  # noqa: F811
    cal = smooth_calibration()
    bag = sim_bags[key]
    pts = in_memory(bag, cal, tmp_path / "ref", **kw)
    opts = ReplayOptions(window_points=window_points_for(bag, profiles), workers=workers,
                         **kw)
    r = compensate_bag(bag, cal, tmp_path / "stream", options=opts, storage="sqlite3")
    assert r.n_windows > 1
    assert r.n_clouds == pts.scan.n_profiles and r.n_points == pts.n_points
    assert r.summary == pts.summary()
    assert bag_diff(tmp_path / "ref", tmp_path / "stream") is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ref", "stream"]   # spool removed


def test_one_window_is_the_in_memory_path_and_the_files_are_identical(sim_bags, tmp_path):  # noqa: F811
    """Whole files: the same output name in two directories gives identical files."""
    cal = smooth_calibration()
    bag = sim_bags["sqlite3"]
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    in_memory(bag, cal, tmp_path / "a" / "out")
    r = compensate_bag(bag, cal, tmp_path / "b" / "out", storage="sqlite3",
                       options=ReplayOptions(window_points=window_points_for(bag, 11)))
    assert r.n_windows > 1
    for name in ("out.db3", "metadata.yaml"):
        assert (tmp_path / "a" / "out" / name).read_bytes() == \
            (tmp_path / "b" / "out" / name).read_bytes(), name
    r = compensate_bag(bag, cal, tmp_path / "whole", storage="sqlite3",
                       options=ReplayOptions(window_points=0))
    assert r.n_windows == 1 and bag_diff(tmp_path / "a" / "out", tmp_path / "whole") is None


def test_the_spool_reads_back_what_the_reader_gave(sim_bags, tmp_path):  # noqa: F811
    """Spilled to disk after a few points or kept in memory: the same window points."""
    bag = sim_bags["messy"]
    pts, _ = load_cell_points([bag])
    for memory in (0, 1000, 10**9):
        plan = plan_scan(bag, spool_dir=tmp_path / f"s{memory}", memory_points=memory)
        assert plan.spool.spilled == (memory < pts.n_points)
        lo, hi = 3, plan.n_profiles - 4
        w = plan.cell_points(lo, hi)
        a, b = pts.scan.offsets[lo], pts.scan.offsets[hi]
        for got, want in ((w.x_s, pts.x_s[a:b]), (w.z_s, pts.z_s[a:b]),
                          (w.scan.pixel, pts.scan.pixel[a:b]), (w.tool_position, pts.tool_position[a:b]),
                          (w.scan.stamp_ns, pts.scan.stamp_ns[lo:hi])):
            assert got.dtype == want.dtype and got.tobytes() == want.tobytes()
        assert plan.summary() == pts.summary()
        plan.spool.close()


def test_scan_stats_are_what_the_whole_scan_uses(sim_bags):  # noqa: F811
    """The statistics from the spool are the whole scan's; a window's normals with them
    equal the whole scan's normals, bit for bit, and differ without them."""
    cal = smooth_calibration()
    bag = sim_bags["sqlite3"]
    pts, _ = load_cell_points([bag])
    he = cal.hand_eye
    from iabc_ros.compensation import compensate_jit as cj

    P = np.empty((pts.n_points, 3))
    cj.forward(pts.x_s, pts.z_s, np.ascontiguousarray(pts.tool_position), he.translation,
               he.rotation, P)
    L = laser_emitter_positions(pts.tool_position, he, cal.emitter_z)
    prof, pix = pts.scan.profile_index(), pts.scan.pixel
    ref, info = normals_organised(P, prof, pix, L, refine="separable",
                                  laser_plane_normal=he.rotation[:, 1], return_info=True)
    plan = plan_scan(bag, memory_points=1000, spool_dir=None)
    st = scan_normal_stats(plan, he, cal.emitter_z, chunk_points=3000)
    assert st["max_distance"] == info["max_distance"]
    s = max(1, len(P) // 4096)
    assert st["origin"].tobytes() == P[::s].mean(axis=0).tobytes()
    assert st["view_mean"].tobytes() == np.mean((L - P)[::s], axis=0).tobytes()
    a, b = 40, 80
    lo, hi = a - 2, b + 2
    sl = slice(int(pts.scan.offsets[lo]), int(pts.scan.offsets[hi]))
    own = slice(int(pts.scan.offsets[a] - pts.scan.offsets[lo]),
                int(pts.scan.offsets[b] - pts.scan.offsets[lo]))
    kw = dict(refine="separable", laser_plane_normal=he.rotation[:, 1])
    exact = normals_organised(P[sl], prof[sl] - lo, pix[sl], L[sl], max_distance=st["max_distance"],
                              scan_stats={"origin": st["origin"], "view_mean": st["view_mean"]}, **kw)
    assert exact[own].tobytes() == ref[sl][own].tobytes()
    local = normals_organised(P[sl], prof[sl] - lo, pix[sl], L[sl], **kw)
    assert local[own].tobytes() != ref[sl][own].tobytes()


def test_windows_keep_the_dense_normals_above_the_grid_limit(sim_bags, tmp_path, monkeypatch):  # noqa: F811
    """Above the dense-grid limit the in-memory normals take the gather path; windows keep
    the dense estimator: equal to the in-memory result computed without the limit."""
    cal = smooth_calibration()
    bag = sim_bags["sqlite3"]
    in_memory(bag, cal, tmp_path / "ref")                 # the real limit: dense
    monkeypatch.setattr(nm, "_DENSE_GRID_LIMIT", 20_000)   # ~260 profiles of 64 px
    r = compensate_bag(bag, cal, tmp_path / "stream", storage="sqlite3",
                       options=ReplayOptions(window_points=window_points_for(bag, 40)))
    assert not r.stats["dense"] and r.n_windows > 1
    assert bag_diff(tmp_path / "ref", tmp_path / "stream") is None


def test_replay_points_are_the_in_memory_points(sim_bags):  # noqa: F811
    cal = smooth_calibration()
    bag = sim_bags["sqlite3"]
    pts, _ = load_cell_points([bag])
    opts = ReplayOptions(window_points=window_points_for(bag, 13))
    ref = {m: compensate_cell_points(pts, cal, traditional=m == "traditional", threads=2)
           for m in ("traditional", "iabc")}
    x0 = float(np.nanmedian(ref["iabc"][:, 0]))
    got = dict(replay_points(bag, cal, ("traditional", "iabc"), options=opts,
                             select=lambda P: P[:, 0] > x0))
    for m, P in ref.items():
        want = P[P[:, 0] > x0]
        assert 0 < want.shape[0] < P.shape[0]
        assert got[m].tobytes() == want.tobytes(), m


def test_an_existing_output_is_refused_and_nothing_is_left_on_errors(sim_bags, tmp_path):  # noqa: F811
    cal = smooth_calibration()
    (tmp_path / "out").mkdir()
    with pytest.raises(IabcError, match="exists"):
        compensate_bag(sim_bags["sqlite3"], cal, tmp_path / "out")
    with pytest.raises(IabcError, match="profile topic /nope"):
        compensate_bag(sim_bags["sqlite3"], cal, tmp_path / "o2",
                       input_kwargs={"profile_topic": "/nope"},
                       options=ReplayOptions(window_points=100))
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
