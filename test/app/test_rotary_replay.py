"""``iabc compensate`` / ``iabc verify`` with a calibration that has a rotary axis: every
point in the turning workpiece frame W (DESIGN, "Rotary workpiece axis").

On the simulator's turning table with the default error field: the calibration sphere
scanned at three still table angles and while turning, the axis calibrated from the
stations (``iabc calibrate-axis``), the bag compensated by ``iabc compensate`` with that
calibration lands on one sphere in W; the same bag with the calibration without the axis
does not (the points are in B, the centre turns with the table); a bag whose JointState
lacks the joint is a one-line error without output; the windows of the streaming replay
give the in-memory path's bag byte for byte."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures_replay import bag_diff
from fixtures_rotary import R, quick_iabc_calibration

from iabc_ros.app.inputs import load_cell_points
from iabc_ros.app.replay import ReplayOptions, compensate_bag, replay_points
from iabc_ros.app.rotary import (
    compensate_cell_points_turning,
    load_rotary_axis,
    rotary_for_points,
    turning_window_spans,
)
from iabc_ros.calibration.calibfile import load_calibration, save_calibration
from iabc_ros.calibration.fitting import fit_sphere
from iabc_ros.cli.parser import main
from iabc_ros.io.bag import read_points_bag, write_points_bag
from iabc_ros.io.cloud import output_clouds
from iabc_ros.io.rotary import read_rotary_track
from iabc_ros.quality.verify import crop_box
from iabc_ros.sim.errorfield import DefaultField
from iabc_ros.sim.turntable import rotary_scenario, write_rotary_bag

ROOT = Path(__file__).resolve().parents[2]
INPUT = dict(profile_topic="/lds/profile", encoder_topic="/axes/joint_states",
             axis_names=("x", "y", "z"), time_offset_s=0.0, max_encoder_gap_s=0.02)


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """(scenario, truth, directory): bags 'bag' (joint 'c') and 'nojoint' (the same recording,
    the joint named 'b'), the calibration 'cal' and 'cal_axis' (+ the axis from the bag's
    stations, by iabc calibrate-axis)."""
    d = tmp_path_factory.mktemp("rotary_compensate")
    s = rotary_scenario(seed=1, error_field=DefaultField())
    scan, enc, theta, truth = s.run()
    write_rotary_bag(d / "bag", scan, enc, theta, joint="c")
    write_rotary_bag(d / "nojoint", scan, enc, theta, joint="b")
    save_calibration(d / "cal", quick_iabc_calibration())
    assert main(["-q", "calibrate-axis", str(d / "bag"), "--calibration", str(d / "cal"),
                 "--rotary-axis", "c", "--sphere-radius", str(R / 1000),
                 "--out", str(d / "cal_axis")]) == 0
    return s, truth, d


def _centres(s, truth, out_bag) -> np.ndarray:
    """(K + 2, 3) the sphere's centre (known radius, trimmed, mm) fitted to the output
    cloud's points of each station and of each turn."""
    clouds = read_points_bag(out_bag)
    t_rel = (np.array([c[0] for c in clouds]) - truth["start_ns"]) * 1e-9
    centres = []
    for name in [f"station_{k}" for k in range(len(s.station_angles))] + ["turn_0", "turn_1"]:
        a, b = s.windows[name]
        P = np.concatenate([c[3] for c, t in zip(clouds, t_rel) if a <= t <= b]) * 1000.0
        P = P[np.all(np.isfinite(P), axis=1)]
        assert len(P) > 2000, name
        fit = fit_sphere(P, radius=R)
        keep = np.abs(fit.residuals) < 5 * 1.4826 * np.median(np.abs(fit.residuals)) + 1e-3
        centres.append(fit_sphere(P[keep], radius=R).center)
    return np.array(centres)


def _spread(c: np.ndarray) -> float:
    return max(float(np.linalg.norm(ci - cj)) for ci in c for cj in c)


def test_compensate_puts_the_sphere_in_w(cell, tmp_path, capsys):
    """With the axis: the sphere's centre at every station and during both turns within
    10 µm of the simulator's truth in W and within 12 µm of each other (the bars of
    test_rotary_job on the same scenario, field and calibration). The simulator's noise
    (1.5 µm along z_s, 0.5 µm along x_s; 3·10^4 points a station, several thousand a turn)
    moves a fitted centre by well under 0.1 µm, and the axis fit's origin is good to
    ~0.3 µm (its standard error); what is left is the quick error model's residual field,
    larger during the turns: here the stations come out within 1 µm, the turns within 5 µm,
    the spread 8 µm, so the bars hold them with some margin and still fail for any frame
    mix-up, which moves the centre by millimetres (below)."""
    s, truth, d = cell
    capsys.readouterr()
    rc = main(["-q", "compensate", str(d / "bag"), "--calibration", str(d / "cal_axis"),
               "--out", str(tmp_path / "w"), "--storage", "sqlite3"])
    assert rc == 0
    line = capsys.readouterr().out
    assert "turning workpiece frame W of rotary joint 'c'" in line, line
    c = _centres(s, truth, tmp_path / "w")
    err = np.linalg.norm(c - s.sphere_center_w, axis=1)
    assert np.all(err < 0.010), err
    assert _spread(c) < 0.012, c
    # without the axis (the same bag, the same hand-eye and model): the points are in B and
    # the centre turns with the table, tens of mm between the stations
    rc = main(["-q", "compensate", str(d / "bag"), "--calibration", str(d / "cal"),
               "--out", str(tmp_path / "b"), "--storage", "sqlite3"])
    assert rc == 0
    assert "rotary" not in capsys.readouterr().out
    c_b = _centres(s, truth, tmp_path / "b")
    assert _spread(c_b[:3]) > 10.0, c_b
    assert np.all(np.linalg.norm(c_b[:3] - s.sphere_center_w, axis=1) > 1.0)


def test_verify_fits_the_sphere_in_w(cell, tmp_path, capsys):
    """``iabc verify`` with the axis: both methods in W; IABC's radius within 8 µm, the
    traditional hand-eye's tens of µm off (as test_rotary_job); --report is refused."""
    import json

    s, truth, d = cell
    capsys.readouterr()
    rc = main(["-q", "verify", str(d / "bag"), "--calibration", str(d / "cal_axis"),
               "--artifact", f"sphere:{R / 1000}", "--json", str(tmp_path / "v.json")])
    assert rc == 0, capsys.readouterr().err
    assert "turning workpiece frame W of rotary joint 'c'" in capsys.readouterr().out
    res = json.loads((tmp_path / "v.json").read_text())["results"]
    assert abs(res["iabc"]["deviation_m"]) < 8e-6, res
    assert abs(res["traditional"]["deviation_m"]) > 2e-5, res
    rc = main(["-q", "verify", str(d / "bag"), "--calibration", str(d / "cal_axis"),
               "--artifact", f"sphere:{R / 1000}", "--report", str(tmp_path / "r.png")])
    err = capsys.readouterr().err
    assert rc == 2 and "rotary axis" in err and err.count("\n") == 1
    assert not (tmp_path / "r.png").exists()


@pytest.mark.parametrize("command", ["compensate", "verify"])
def test_a_bag_without_the_joint_is_a_one_line_error(cell, tmp_path, capsys, command):
    s, truth, d = cell
    capsys.readouterr()
    args = ["--out", str(tmp_path / "o")] if command == "compensate" else \
        ["--artifact", f"sphere:{R / 1000}", "--json", str(tmp_path / "o")]
    rc = main(["-q", command, str(d / "nojoint"), "--calibration", str(d / "cal_axis"), *args])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("iabc: error: ") and err.count("\n") == 1, err
    assert "rotary joint 'c' is not among the JointState names" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == []     # no output, no spool


def _in_memory(bag, cal, axis, out, time_offset_s=0.0):
    """Load the whole bag, θ at the profiles, compensate the whole scan in W, write."""
    kw = {**INPUT, "time_offset_s": time_offset_s}
    pts, _ = load_cell_points([bag], **kw)
    track = read_rotary_track([bag], axis.joint, INPUT["encoder_topic"])
    pts, th, n_drop = rotary_for_points(pts, track, time_offset_s=time_offset_s,
                                        max_encoder_gap_s=INPUT["max_encoder_gap_s"])
    P = compensate_cell_points_turning(pts, th, cal, axis, threads=2)
    write_points_bag(out, pts.scan.stamp_ns,
                     ((h, w, xyz) for _, h, w, xyz in output_clouds(pts.scan, P)),
                     storage="sqlite3")
    return pts, P, n_drop


def test_streaming_equals_in_memory(cell, tmp_path):
    """Windows of about 60 profiles: the in-memory bag, message for message; iabc verify's
    points too."""
    s, truth, d = cell
    bag = d / "bag"
    cal = load_calibration(d / "cal_axis")
    axis = load_rotary_axis(d / "cal_axis")
    pts, P, n_drop = _in_memory(bag, cal, axis, tmp_path / "ref")
    wp = int(pts.n_points / pts.scan.n_profiles * 60)
    opts = ReplayOptions(window_points=wp, rotary_axis=axis)
    r = compensate_bag(bag, cal, tmp_path / "stream", options=opts, input_kwargs=INPUT,
                       storage="sqlite3")
    assert r.n_windows > 5 and r.n_clouds == pts.scan.n_profiles
    assert "turning workpiece frame W of rotary joint 'c'" in r.summary
    assert bag_diff(tmp_path / "ref", tmp_path / "stream") is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ref", "stream"]   # spool removed
    # the same windows for iabc verify (its points in scan order)
    (m, Q), = replay_points(bag, cal, ["iabc"], select=crop_box, input_kwargs=INPUT,
                            options=opts)
    want = P[crop_box(P)]
    assert len(Q) > 0.9 * pts.n_points and Q.tobytes() == want.tobytes()


def test_forked_workers_and_a_time_offset_equal_in_memory(cell, tmp_path):
    """``iabc compensate --workers 2`` in windows of about 25 profiles with a time offset
    (θ taken at the shifted stamps, like the axes): the in-memory bag. In a process of its
    own: a worker forked from this one, which has run the error model's OpenMP predictions,
    would hang in its first prediction (libgomp's threads do not survive a fork)."""
    s, truth, d = cell
    cal = load_calibration(d / "cal_axis")
    axis = load_rotary_axis(d / "cal_axis")
    pts, _, n_drop = _in_memory(d / "bag", cal, axis, tmp_path / "ref", time_offset_s=0.004)
    assert n_drop == 0
    wp = int(pts.n_points / pts.scan.n_profiles * 25)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "iabc_ros.cli", "compensate", str(d / "bag"),
                        "--calibration", str(d / "cal_axis"), "--out", str(tmp_path / "stream"),
                        "--storage", "sqlite3", "--workers", "2", "--window-points", str(wp),
                        "--time-offset", "0.004"],
                       env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "turning workpiece frame W of rotary joint 'c'" in p.stdout
    assert bag_diff(tmp_path / "ref", tmp_path / "stream") is None
    # and the offset matters: without it the angles, and so the points, differ
    _in_memory(d / "bag", cal, axis, tmp_path / "zero")
    assert bag_diff(tmp_path / "ref", tmp_path / "zero") is not None


def test_windows_start_where_the_blocks_restart():
    """A still run is never cut; a turn is cut where the context's blocks end at the cut."""
    counts = np.full(40, 10)
    theta = np.concatenate([np.zeros(15), 0.5 + 0.003 * np.arange(15), np.full(10, 1.0)])
    spans = turning_window_spans(theta, counts, 1, context=2)
    starts = [a for a, _ in spans]
    assert starts[0] == 0 and spans[-1][1] == 40
    assert all(a == b for (_, a), (b, _) in zip(spans, spans[1:]))
    assert not set(starts) & (set(range(1, 15)) | set(range(31, 40)))
    assert {15, 16, 29, 30} <= set(starts)
    # a slower turn: blocks of two profiles, each a cut (the context's profiles before it
    # form a block of their own)
    starts = [a for a, _ in turning_window_spans(0.0015 * np.arange(40), counts, 1, context=2)]
    assert starts == list(range(0, 40, 2))
    # slower still: the two context profiles and the block's first share a block, no cut
    assert turning_window_spans(0.0009 * np.arange(40), counts, 1, context=2) == [(0, 40)]
    # empty profiles take the angle before them; a window does not start at one
    counts[16] = 0
    starts = [a for a, _ in turning_window_spans(theta, counts, 1, context=2)]
    assert 16 not in starts and 15 in starts and 17 in starts


@pytest.mark.parametrize("policy", ["profile", "point"])
def test_the_support_policy_in_w_is_compensate_cell_points(cell, policy):
    """A model with a feature support: at θ ≡ 0 about an axis through B's origin (W = B) the
    turning compensation gives compensate_cell_points' points and support counts, with
    profiles left uncorrected (a support built from half the scan's features)."""
    from dataclasses import replace

    from iabc_ros.app.compensate import compensate_cell_points
    from iabc_ros.calibration.support import FeatureSupport, SupportStats
    from iabc_ros.compensation.compensate import compensate_points
    from iabc_ros.core.rotary import RotaryAxis

    s, truth, d = cell
    cal = quick_iabc_calibration()
    pts, _ = load_cell_points([d / "bag"], **INPUT)
    res = compensate_points(pts.x_s, pts.z_s, pts.tool_position, pts.scan.profile_index(),
                            pts.scan.pixel, cal.hand_eye, cal.model, z_l=cal.emitter_z)
    X = res.features[pts.x_s < np.median(pts.x_s)]
    cal = replace(cal, support=FeatureSupport.from_features(X, dilate=0))
    axis = RotaryAxis("c", (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    st_b, st_w = SupportStats(), SupportStats()
    n = pts.scan.n_profiles
    P_b = compensate_cell_points(pts, cal, support_policy=policy, stats=st_b,
                                 count_profiles=(10, n - 10))
    P_w = compensate_cell_points_turning(pts, np.zeros(n), cal, axis, support_policy=policy,
                                         stats=st_w, count_profiles=(10, n - 10))
    np.testing.assert_allclose(P_w, P_b, rtol=0, atol=1e-9)
    assert st_w == st_b and st_b.uncorrected > 1000, st_b
    P_none = compensate_cell_points_turning(pts, np.zeros(n), cal, axis, support_policy="none")
    assert np.nanmax(np.abs(P_none - P_w)) > 1e-3
