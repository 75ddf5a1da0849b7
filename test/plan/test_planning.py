"""Calibration path planning (paper Fig. 7): geometry, exports (CSV / YAML / G-code), and the
planned path driven through the synthetic cell: coverage passes, Kernel 1 recovers the truth."""

from __future__ import annotations

import argparse
import math
import re

import numpy as np
import pytest

from iabc_ros.cli.parser import add_plan_arguments
from iabc_ros.cli.plan import cmd_plan_path
from iabc_ros.plan import planning
from iabc_ros.quality.coverage import check_coverage
from iabc_ros.sim.errorfield import NoError
from iabc_ros.calibration.kernel1 import solve_hand_eye
from iabc_ros.core.sync import synchronise
from iabc_ros.plan.planning import (PlanningError, SensorRange, load_waypoints, plan_calibration_path,
                               waypoints_to_trajectory)
from iabc_ros.sim import (CALIBRATION_SPHERE_RADIUS, SimConfig, Sphere, default_hand_eye,
                          nominal_hand_eye, simulate_scan)
from iabc_ros.core.types import HandEye

R = CALIBRATION_SPHERE_RADIUS
TRUTH = default_hand_eye()
GUESS = nominal_hand_eye(TRUTH)  # translation to whole mm, angles to k·90°


@pytest.fixture(scope="module")
def plan():
    # the bundled calibration bag's path: 10 offsets along the line x 5 depth layers, arcs only
    return plan_calibration_path(R, (0.0, 0.0, 0.0), GUESS, SensorRange(), n_x=10, n_z=5,
                                 lengthwise=(0, 0))


# ---------------------------------------------------------------------------------------
def test_defaults_follow_the_sensor_and_the_sphere():
    p = plan_calibration_path(R, (1.0, 2.0, 3.0), GUESS)
    q = p.parameters
    assert (q["n_x"], q["n_z"]) == (5, 5)  # the paper's 10 x 10 is --layers 10 10
    assert q["crown_depths"] == pytest.approx([7.0, -6.0])  # ±8 mm range: top − 1, bottom + 2
    assert q["x_span"] == pytest.approx(15.0 + 2 * R * math.sin(0.7))
    assert q["y_span"] == pytest.approx(2 * R) and q["arc_radius"] == pytest.approx(1.25 * R)
    # 25 arcs, then 5 x 5 sweeps along the line
    assert q["lengthwise"] == [5, 5] and q["lengthwise_beta"] == pytest.approx(0.6)
    assert p.waypoints.n_sweeps == 50 and p.trajectory.n_sweeps == 50
    # another sensor: the crown depths follow its measuring range
    q2 = plan_calibration_path(R, sensor=SensorRange(30.0, (100.0, 140.0), 120.0), n_x=2, n_z=2).parameters
    assert q2["crown_depths"] == pytest.approx([20.0 - 2.5, -20.0 + 5.0])
    assert q2["x_span"] == pytest.approx(30.0 + 2 * R * math.sin(0.7))


def test_waypoints_sample_the_arcs_within_the_chord_tolerance(plan):
    wp, traj = plan.waypoints, plan.trajectory
    tol = plan.parameters["chord_tolerance"]
    arcs = {s.sweep: [] for s in traj.segments if s.kind == "arc" and s.record}
    for s in traj.segments:
        if s.kind == "arc" and s.sweep >= 0:
            arcs[s.sweep].append(s)
    assert len(arcs) == 50
    for k, segs in arcs.items():
        s = segs[0]
        idx = np.nonzero(wp.sweep == k)[0]
        assert idx.size >= 10
        pts = wp.position[np.concatenate([[idx[0] - 1], idx])]  # include the arc's start point
        d = np.linalg.norm(pts - s.center, axis=1)
        np.testing.assert_allclose(d, s.radius, atol=1e-9)
        mid = 0.5 * (pts[1:] + pts[:-1])
        sag = s.radius - np.linalg.norm(mid - s.center, axis=1)
        assert sag.max() <= tol * (1 + 1e-9) and sag.max() > 0.3 * tol
        assert np.all(wp.record[idx])
        np.testing.assert_allclose(wp.feed[idx], plan.parameters["speed"], rtol=1e-9)
    # transitions are not recording, at the transit speed
    tr = wp.sweep < 0
    assert not wp.record[tr].any()
    np.testing.assert_allclose(wp.feed[tr][1:], plan.parameters["transit_speed"], rtol=1e-9)


def test_planned_path_through_the_simulator_passes_coverage_and_kernel1(plan):
    """The controller drives the exported polyline; the synthetic cell (NoError, 2 µm noise)
    sees a scan whose coverage passes and whose cold-start hand-eye is the truth."""
    traj = waypoints_to_trajectory(plan.waypoints)
    cfg = SimConfig(hand_eye=TRUTH, error_field=NoError(), n_pixels=128, profile_rate_hz=200.0,
                    encoder_rate_hz=500.0, noise_mm=0.002, seed=7)
    scan, enc, _ = simulate_scan([Sphere((0.0, 0.0, 0.0), R)], traj, cfg)
    pts = synchronise(scan, enc)
    assert pts.n_points > 100_000
    rep = check_coverage(pts.x_s, pts.z_s, pts.tool_position, sphere_radius=R)
    assert rep.verdict == "ok", rep.format()
    assert rep.pairs["x_s×alpha"].occupied >= 0.8, rep.format()
    k1 = solve_hand_eye(pts.x_s, pts.z_s, pts.tool_position, radius=R)
    assert np.max(np.abs(k1.hand_eye.translation - TRUTH.translation)) < 0.002  # 2 µm
    assert np.max(np.abs(k1.hand_eye.angles - TRUTH.angles)) < 20e-6  # 20 µrad
    assert not k1.ill_conditioned


def test_default_path_puts_the_crown_under_the_whole_line(tmp_path, capsys):
    """``iabc plan-path`` with its defaults (5 x 5 arcs, then 5 x 5 sweeps along the line):
    the crown passes under every part of the laser line at every depth — the simulated
    scan's joint coverage x_s × α is (nearly) full, not only its spans — and the command
    says how long the path takes."""
    ap = argparse.ArgumentParser()
    add_plan_arguments(ap)
    args = ap.parse_args(["--sphere-radius", "0.0099969", "--translation", "0.002", "-0.001",
                          "-0.130", "--out", str(tmp_path / "plan"), "--check"])
    assert cmd_plan_path(args) == 0
    text = capsys.readouterr().out
    assert "verdict: OK" in text, text
    m = re.search(r"calibration path: (\d+) x (\d+) arcs \+ (\d+) x (\d+) sweeps along the line "
                  r"[^,]*, .*, ([\d.]+) s at the programmed feeds", text)
    assert m, text
    nx, nz, nb, nl, duration = (*(int(m.group(i)) for i in range(1, 5)), float(m.group(5)))
    assert (nx, nz, nb, nl) == (5, 5, 5, 5)
    wp = load_waypoints(tmp_path / "plan" / "calibration_path.csv")
    assert duration == pytest.approx(wp.duration, abs=0.05) and duration > 60.0
    occ = {k: int(v) for k, v in re.findall(r"(x_s × α|d_SZ × α|x_s × β) (\d+) %", text)}
    # x_s × α on its finer 20 x 20 grid, the other pairs on 10 x 10
    assert occ["x_s × α"] >= 85 and min(occ.values()) >= 85, text
    # geometry: the paper's 10 offsets put the crown under the line at most 1/5 of the line
    # apart (3.1 mm of 15; 7: 4.6 mm, x_s × α 70 % of 20 x 20; 5: 7.0 mm, 45 %, which the
    # default's sweeps along the line make up for), and the depth layers step through the
    # range at most 1/4 of it apart
    p = plan_calibration_path(R, (0.0, 0.0, 0.0), GUESS, n_x=10, n_z=10).parameters
    fov = p["sensor"]["fov_width"]
    xo = np.linspace(-0.5 * p["x_span"], 0.5 * p["x_span"], p["n_x"])
    under = np.sort(np.concatenate([[-0.5 * fov], xo[np.abs(xo) <= 0.5 * fov], [0.5 * fov]]))
    assert np.diff(under).max() <= fov / 4.5
    z, d = p["crown_depths"], p["sensor"]["d_sz_range"]
    assert abs(z[1] - z[0]) / (p["n_z"] - 1) <= 0.25 * (d[1] - d[0])


# ---------------------------------------------------------------------------------------
_WORD = re.compile(r"([A-Z])([-+]?\d*\.?\d+)")


def parse_gcode(text: str):
    """A tiny G-code interpreter: G0/G1 (modal), G90/G91, F (mm/min), comments in (), any
    other block (M-codes) is an event. Returns the blocks between '(begin path)' and
    '(end path)' as (position mm, feed mm/s, recording) plus the position at '(begin path)'."""
    pos = np.full(3, np.nan)
    absolute, motion, feed = True, None, None
    recording = False
    out, start, inside = [], None, False
    units = set()
    for raw in text.splitlines():
        comments = re.findall(r"\(([^)]*)\)", raw)
        line = re.sub(r"\([^)]*\)", "", raw).strip().upper()
        if "begin path" in comments:
            inside, start = True, pos.copy()
        if "end path" in comments:
            inside = False
        if not line or line == "%":
            continue
        if line in ("M62 P0", "M63 P0"):
            recording = line == "M62 P0"
            continue
        words = _WORD.findall(line)
        target = pos.copy()
        moved = False
        for letter, val in words:
            v = float(val)
            if letter == "G":
                g = int(v)
                if g in (0, 1):
                    motion = g
                elif g == 90:
                    absolute = True
                elif g == 91:
                    absolute = False
                else:
                    units.add(g)
            elif letter in "XYZ":
                i = "XYZ".index(letter)
                target[i] = v if absolute else (0.0 if np.isnan(pos[i]) else pos[i]) + v
                moved = True
            elif letter == "F":
                feed = v
            elif letter == "M":
                units.add(f"M{int(v)}")
        if moved:
            assert motion in (0, 1), f"motion without G0/G1: {raw}"
            pos = target
            if inside:
                assert motion == 1
                out.append((pos.copy(), feed / 60.0, recording))
    return start, out, units


def test_gcode_parses_back_to_the_waypoints(plan, tmp_path):
    path = tmp_path / "p.ngc"
    planning.write_gcode(plan, path, trigger_on="M62 P0", trigger_off="M63 P0")
    text = path.read_text()
    assert "G21" in text and "G90" in text and "G94" in text and text.rstrip().endswith("%")
    start, moves, codes = parse_gcode(text)
    wp = plan.waypoints
    assert {21, 94, 17} <= codes and "M2" in codes
    np.testing.assert_allclose(start, wp.position[0], atol=1e-4)
    assert len(moves) == len(wp) - 1
    P = np.array([m[0] for m in moves])
    np.testing.assert_allclose(P, wp.position[1:], atol=5e-5)  # X.4f
    np.testing.assert_allclose([m[1] for m in moves], wp.feed[1:], atol=0.05 / 60 + 1e-12)
    assert [m[2] for m in moves] == wp.record[1:].tolist()
    # without trigger codes there is no M62/M63 but the same motion
    _, moves2, codes2 = parse_gcode(planning.gcode_text(plan))
    assert "M62" not in codes2 and len(moves2) == len(moves)
    with pytest.raises(PlanningError):
        planning.gcode_text(plan, trigger_on="M62 P0")


def test_csv_and_yaml_round_trip(plan, tmp_path):
    files = plan.write(tmp_path / "out")
    assert [f.name for f in files] == ["calibration_path.csv", "calibration_path.yaml", "calibration_path.ngc"]
    for f in files[:2]:
        wp = load_waypoints(f)
        np.testing.assert_allclose(wp.position, plan.waypoints.position, atol=1e-7)
        np.testing.assert_allclose(wp.feed, plan.waypoints.feed, rtol=1e-9)
        assert wp.record.tolist() == plan.waypoints.record.tolist()
        assert wp.sweep.tolist() == plan.waypoints.sweep.tolist()
    import yaml

    doc = yaml.safe_load(files[1].read_text())
    assert doc["schema"] == planning.PATH_SCHEMA
    assert doc["parameters"]["sphere_radius_m"] == pytest.approx(R * 1e-3)
    assert doc["summary"]["n_sweeps"] == 50
    assert files[0].read_text().splitlines()[0] == "x_m,y_m,z_m,feed_m_s,record,sweep"
    with pytest.raises(PlanningError, match="exists"):
        plan.write(tmp_path / "out")


def test_refusals():
    with pytest.raises(PlanningError, match="looking"):
        plan_calibration_path(R, hand_eye_guess=HandEye([0, 0, -130], [math.pi, 0, 0]))
    with pytest.raises(PlanningError, match="outside the measuring range"):
        plan_calibration_path(R, crown_depths=(9.0, -6.0))
    with pytest.raises(PlanningError, match="diameter"):
        plan_calibration_path(R, y_span=30.0, arc_radius=12.0)
    with pytest.raises(PlanningError):
        plan_calibration_path(-1.0)
    with pytest.raises(PlanningError):
        SensorRange(15.0, (88.0, 72.0))
