"""One settings schema (iabc_ros.app.settings) feeds the command line and both nodes: every
flag and every declared node parameter is an option of the schema, with the option's default,
and the library objects built from either side are the same."""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
import pytest

from iabc_ros.app import settings as S
from iabc_ros.app.settings import (OPTIONS, CalibrationSettings, CompensationSettings,
                                   InputSettings, option, values_from_args)
from iabc_ros.cli.parser import build_parser

#: arguments of the subcommands that are not settings of the job but what to run it on
#: (its input and output paths, the report format) or the dispatch itself
NOT_SETTINGS = {"bags", "bag", "out", "overwrite", "storage", "json", "png", "box", "artifact", "plane",
                "report", "command", "quiet", "func",
                # how iabc compensate / verify run on this machine (memory), not what they do
                "window_points"}
#: ``iabc coverage``'s own thresholds (quality.coverage.CoverageConfig): they judge a scan,
#: they are not settings of a calibration or a compensation
COVERAGE_CONFIG = {"fov_half_width", "measuring_range", "angle_range", "bins", "min_count",
                   "min_occupied", "angle_extent", "seed"}
REQUIRED = {"calibrate": ["--sphere-radius", "0.01", "--out", "x"],
            "compensate": ["--calibration", "c", "--out", "x"],
            "verify": ["--calibration", "c", "--artifact", "sphere:0.01"],
            "coverage": ["--sphere-radius", "0.01"]}
POSITIONAL = {"calibrate": ["b"], "compensate": ["b"], "verify": ["b"], "coverage": ["b"]}


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        return list(a) == list(b)
    return a == b and type(a) is type(b)


def _defaults(command: str):
    ap = build_parser()
    return ap.parse_args([command, *POSITIONAL[command], *REQUIRED[command]])


@pytest.mark.parametrize("command", sorted(REQUIRED))
def test_every_flag_is_an_option_with_its_default(command):
    args = _defaults(command)
    required = {o.name for o in OPTIONS if o.required}
    settings_dests = set(vars(args)) - NOT_SETTINGS
    if command == "coverage":
        settings_dests -= COVERAGE_CONFIG
    names = {o.name for o in OPTIONS}
    assert settings_dests <= names, settings_dests - names
    offered = {o.name for o in S.cli_options(command)}
    assert settings_dests == offered
    for name in settings_dests - required:
        assert _same(getattr(args, name), option(name).default), (command, name)
    # the flags are spelled as the parameter names are (snake_case -> kebab-case), but for
    # these two, whose flags read better
    other = {"profile_time_offset": "--time-offset", "use_error_model": "--error-model"}
    for o in S.cli_options(command):
        assert o.flag == other.get(o.name, "--" + o.name.replace("_", "-"))


def _declared(node_cls, **params):
    rclpy = pytest.importorskip("rclpy")
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    try:
        from rclpy.parameter import Parameter

        overrides = [Parameter(k, value=v) for k, v in params.items()]
        node = node_cls(context=ctx, parameter_overrides=overrides)
        try:
            # ROS's own parameters: use_sim_time, the type description service, and the
            # standard QoS overrides (qos_overrides.<topic>.*) of the nodes' topics
            return {name: p.value for name, p in node._parameters.items()
                    if name not in ("use_sim_time", "start_type_description_service")
                    and not name.startswith("qos_overrides.")}
        finally:
            node.close()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.mark.ros
@pytest.mark.parametrize("which", ["calibration", "compensation"])
def test_every_node_parameter_is_an_option_with_its_default(which, tmp_path):
    if which == "calibration":
        from iabc_ros.nodes.calibration_node import CalibrationNode as cls

        declared = _declared(cls, output_dir=str(tmp_path), spool=False)
        declared["output_dir"], declared["spool"] = "", True  # the overrides above
    else:
        from iabc_ros.nodes.compensation_node import CompensationNode as cls

        declared = _declared(cls)
    want = {o.name: o.default for o in S.node_options(which)}
    assert set(declared) == set(want)
    for name, value in declared.items():
        v = list(value) if hasattr(value, "__len__") and not isinstance(value, str) else value
        assert _same(v, want[name]), (which, name, v, want[name])


def test_cli_and_node_values_give_the_same_settings():
    """The same SI values through either side give equal library objects; the dataclasses'
    own defaults are the options' defaults."""
    args = _defaults("calibrate")
    from_cli = CalibrationSettings.from_values(values_from_args(args, "calibrate"))
    node_params = {o.name: o.default for o in S.node_options("calibration")}
    node_params["sphere_radius"] = 0.01
    from_node = CalibrationSettings.from_values(node_params)
    assert from_cli == from_node
    assert from_cli == CalibrationSettings(sphere_radius_mm=10.0)
    assert InputSettings.from_values(node_params) == InputSettings()
    assert CompensationSettings.from_values({}) == CompensationSettings()
    comp_args = _defaults("compensate")
    assert CompensationSettings.from_values(values_from_args(comp_args, "compensate")) == \
        CompensationSettings(calibration="c")


def test_library_defaults_agree_with_the_schema():
    from iabc_ros.calibration import automl
    from iabc_ros.calibration.iabc import IabcConfig

    cfg = IabcConfig(radius=10.0)
    lib = CalibrationSettings(sphere_radius_mm=10.0)
    for name in ("preset", "search", "max_points", "cv_folds", "max_iterations", "seed", "workers",
                 "residual", "loss", "method", "min_improvement", "estimate_time_offset",
                 "later_candidates"):
        assert getattr(cfg, name) == getattr(lib, name), name
    assert np.allclose(cfg.center, lib.sphere_center_mm) and cfg.z_l == lib.emitter_z_mm
    assert S.SEARCH_MODES == tuple(automl.SEARCH_MODES)
    assert set(S.LATER_CANDIDATES) == {"auto", *automl.LATER_CANDIDATES_MODES}
    assert {f.name for f in fields(CompensationSettings)} <= {o.name for o in OPTIONS}


def test_bad_values_get_the_same_reason_on_both_sides(capsys):
    from iabc_ros.cli.parser import main

    assert main(["calibrate", "b", "--sphere-radius", "0.01", "--cv-folds", "1", "--out", "x"]) == 2
    err = capsys.readouterr().err.strip()
    reason = S.check_value("cv_folds", 1)
    assert reason and err == f"iabc: error: --cv-folds: {reason}"
    assert S.check_value("sphere_radius", 9.9969) and "metres" in S.check_value("sphere_radius", -1.0)
    assert S.check_value("sphere_radius", 0.0, startup=True) is None
    assert S.check_value("profile_time_offset", math.nan) is None
    assert S.check_value("axis_names", ["x", "x", "z"])
    assert S.check_value("normals", "kdtree") and S.check_value("normals", "") is None
