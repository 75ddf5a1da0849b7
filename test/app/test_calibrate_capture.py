"""``app.calibrate.calibrate_capture`` (the calibration node's job, without ROS): the
``before_save`` hook adds to what is saved, and a hook that fails loses nothing."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from iabc_ros.app.calibrate import calibrate_capture
from iabc_ros.app.settings import node_options
from iabc_ros.calibration.calibfile import load_calibration
from iabc_ros.io.cloud import ParsedProfile
from iabc_ros.live.capture import EncoderStore, ProfileStore
from iabc_ros.quality.coverage import attach_coverage
from iabc_ros.sim import calibration_scenario


@pytest.fixture(scope="module")
def capture():
    scan, enc, _ = calibration_scenario(seed=5, n_layers=(3, 2)).run()
    profiles, encoders = ProfileStore(), EncoderStore()
    for i in range(scan.n_profiles):
        a, b = scan.offsets[i], scan.offsets[i + 1]
        profiles.append(ParsedProfile(scan.x_s[a:b] * 1e-3, scan.z_s[a:b] * 1e-3,
                                      np.asarray(scan.pixel[a:b], np.int32), int(scan.height[i]),
                                      int(scan.width[i]),
                                      int(scan.stamp_ns[i]), scan.frame_id))
    for t, p in zip(enc.stamp_ns, enc.position):
        assert encoders.add(int(t), np.asarray(p) * 1e-3) == "ok"
    return profiles, encoders


def _params(tmp_path):
    p = {o.name: o.default for o in node_options("calibration")}
    p.update(sphere_radius=0.0099969, output_dir=str(tmp_path), max_points=20_000,
             max_iterations=1, cv_folds=2)
    return p


def test_the_hook_adds_to_the_saved_calibration(capture, tmp_path):
    job = calibrate_capture(*capture, _params(tmp_path), cancel=threading.Event(),
                            before_save=attach_coverage)
    assert job.state == "done", job.result
    cov = job.result["summary"]["coverage"]
    # 3 offsets along the line: the crown under a fraction of it, so the check warns
    assert cov["verdict"] == "warn" and cov["occupied_fraction"]["x_s_alpha"] < 0.8, cov
    assert load_calibration(job.result["output_dir"], load_model=False).source.extra["coverage"] == cov


def test_a_failing_hook_loses_nothing(capture, tmp_path, capsys):
    def broken(outcome, points):
        raise RuntimeError("the extra check broke")

    job = calibrate_capture(*capture, _params(tmp_path), cancel=threading.Event(),
                            before_save=broken)
    assert job.state == "done" and job.result["success"], job.result
    assert "coverage" not in job.result["summary"]
    assert load_calibration(job.result["output_dir"], load_model=False).hand_eye is not None
    assert "the extra check broke" in capsys.readouterr().err
