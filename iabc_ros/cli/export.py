"""``iabc export CAL --format urdf|static-tf|yaml``: a calibration's transforms for URDF,
MoveIt and TF users who do not run the compensation node.

The transforms are the ones the compensation node puts on ``/tf_static``
(:mod:`iabc_ros.nodes.frames`): ``tool -> sensor`` (by default the hand-eye valid for
uncompensated points, ``frames.tf_hand_eye`` of calibration.yaml; ``--hand-eye final``
for IABC's, valid only with its error model) and ``base -> workpiece`` (the identity:
the sphere-centre convention). Frame names: the calibration's ``frames``, or the flags.

``urdf``       ``<link>`` + fixed ``<joint>`` elements. The rotation is written as URDF's
               ``rpy`` — fixed-axis roll, pitch, yaw, ``R = Rz(yaw) Ry(pitch) Rx(roll)``
               — converted from the matrix: our XYZ Euler angles (``R = Rx(a) Ry(b)
               Rz(c)``) are a different triple and must never be copied into ``rpy``.
``static-tf``  the Jazzy ``ros2 run tf2_ros static_transform_publisher`` command lines
               (named flags, metres, the quaternion form: no Euler convention involved).
``yaml``       plain YAML: translation (m), quaternion xyzw, URDF rpy, XYZ Euler, 4x4.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np
import yaml

from ..calibration.calibfile import load_calibration
from ..core.fsutil import atomic_write_text
from ..core.geometry import matrix_to_euler_xyz
from ..nodes.frames import StaticTransform, calibration_transforms, tf_hand_eye_choice

__all__ = ["cmd_export", "export_text", "urdf_snippet", "static_tf_commands", "plain_yaml"]

FORMATS = ("urdf", "static-tf", "yaml")


def _num(v: float) -> str:
    """Shortest round-trip decimal (no '-0')."""
    return repr(float(v) + 0.0)


def _floats(v: Any) -> list[float]:
    return [float(x) + 0.0 for x in v]


def urdf_snippet(transforms: list[StaticTransform], header: list[str]) -> str:
    lines = ["<!-- " + h.replace("--", "-") + " -->" for h in header]
    for t in transforms:
        xyz = " ".join(_num(v) for v in t.translation_m)
        rpy = " ".join(_num(v) for v in t.urdf_rpy)
        lines += [f'<link name="{t.child}"/>',
                  f'<joint name="{t.parent}_to_{t.child}" type="fixed">',
                  f'  <parent link="{t.parent}"/>',
                  f'  <child link="{t.child}"/>',
                  f'  <origin xyz="{xyz}" rpy="{rpy}"/>',
                  "</joint>"]
    return "\n".join(lines) + "\n"


def static_tf_commands(transforms: list[StaticTransform], header: list[str]) -> str:
    lines = ["# " + h for h in header]
    for t in transforms:
        x, y, z = (_num(v) for v in t.translation_m)
        qx, qy, qz, qw = (_num(v) for v in t.quaternion_xyzw)
        lines.append(f"ros2 run tf2_ros static_transform_publisher --x {x} --y {y} --z {z} "
                     f"--qx {qx} --qy {qy} --qz {qz} --qw {qw} "
                     f"--frame-id {t.parent} --child-frame-id {t.child}")
    return "\n".join(lines) + "\n"


def plain_yaml(transforms: list[StaticTransform], header: list[str], which: str,
               source: str) -> str:
    doc = {"source": source, "hand_eye": which, "transforms": []}
    for t in transforms:
        doc["transforms"].append({
            "parent_frame": t.parent, "child_frame": t.child,
            "translation_m": _floats(t.translation_m),
            "quaternion_xyzw": _floats(t.quaternion_xyzw),
            "urdf_rpy_rad": _floats(t.urdf_rpy),
            "euler_xyz_rad": _floats(matrix_to_euler_xyz(t.rotation)),
            "matrix_m": [_floats(row) for row in t.matrix],
        })
    notes = ["# " + h for h in header] + [
        "# parent_T_child: maps child coordinates into the parent frame.",
        "# urdf_rpy_rad: R = Rz(yaw) Ry(pitch) Rx(roll) (URDF <origin rpy>, tf2 setRPY);",
        "# euler_xyz_rad: R = Rx(a) Ry(b) Rz(c) (calibration.yaml's angles): not URDF rpy."]
    return "\n".join(notes) + "\n" + yaml.safe_dump(doc, sort_keys=False,
                                                     default_flow_style=None)


def export_text(cal_dir: str, fmt: str, which: str | None = None,
                frames: dict | None = None) -> str:
    """The export of a calibration directory in ``fmt`` (see the module docstring)."""
    calib = load_calibration(cal_dir, load_model=False)
    which = which or tf_hand_eye_choice(calib)
    names = dict(calib.frames)
    names.update({k: v for k, v in (frames or {}).items() if v})
    transforms = calibration_transforms(calib, names, which)
    valid = ("valid for uncompensated points" if which == "traditional"
             else "valid only together with the error model")
    header = [f"iabc_ros calibration {calib.path}/calibration.yaml (created {calib.created})",
              f"{names['tool']} -> {names['sensor']}: the {which} hand-eye tool_T_lds, {valid}"]
    if len(transforms) > 1:
        header.append(f"{names['base']} -> {names['workpiece']}: identity (the workpiece frame "
                      "is the base frame; the calibration sphere centre is at "
                      f"{_centre(calib)} m in it)")
    if fmt == "urdf":
        header.append("rpy = URDF fixed-axis roll pitch yaw (Rz Ry Rx), converted from the "
                      "matrix; calibration.yaml's XYZ Euler angles are not rpy")
        return urdf_snippet(transforms, header)
    if fmt == "static-tf":
        return static_tf_commands(transforms, header)
    if fmt == "yaml":
        return plain_yaml(transforms, header, which, f"{calib.path}/calibration.yaml")
    raise ValueError(f"unknown format {fmt!r}")


def _centre(calib: Any) -> str:
    return "[" + ", ".join(f"{v:g}" for v in np.asarray(calib.sphere_center) * 1e-3) + "]"


def cmd_export(args: argparse.Namespace, progress: Any = None) -> int:
    frames = {"base": args.base_frame, "tool": args.tool_frame, "sensor": args.sensor_frame,
              "workpiece": args.workpiece_frame}
    text = export_text(args.calibration, args.format, args.hand_eye, frames)
    if args.out:
        atomic_write_text(args.out, text)
    else:
        sys.stdout.write(text)
    return 0
