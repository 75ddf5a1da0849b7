"""The calibration as TF transforms (no rclpy here: ``iabc export`` uses it too).

Frames (the nodes' parameters ``base_frame``, ``tool_frame``, ``sensor_frame``,
``workpiece_frame``; defaults ``base``, ``tool``, ``lds``, ``workpiece``; recorded in
``calibration.yaml``'s ``frames`` section):

``tool_frame -> sensor_frame``
    the hand-eye ``tool_T_lds``: ``p_tool = t + R p_lds`` with ``R = Rx(a) Ry(b) Rz(c)``.
    In TF a transform with ``header.frame_id = tool`` and ``child_frame_id = lds`` is
    exactly this map (child coordinates into the parent). Under the TF names goes the
    hand-eye that is right for *uncompensated* points — the sensor's raw profiles, which
    is what RViz, MoveIt or a controller transforms with TF: ``frames.tf_hand_eye`` in
    ``calibration.yaml``, ``traditional`` (the iteration-0 hand-eye, Kernel 1 on the raw
    points). IABC's final hand-eye was solved together with the error model and is only
    valid with it (``docs/PERFORMANCE.md``, "Which hand-eye TF publishes").
``base_frame -> workpiece_frame``
    the identity: the sphere-centre convention. IABC's model has the workpiece frame W
    equal to the base frame B of the axes, and from a sphere scan only ``t_TS - c`` is
    observable (DESIGN §1), so the calibration fixes the origin of both: in base =
    workpiece the calibration sphere's centre is at ``sphere_center`` (default: the
    origin) and the tool frame is at the axis readings (x, y, z). The compensated clouds
    (``/iabc/points``, frame ``workpiece_frame``) are in this frame. With a rotary
    workpiece axis (a calibration's ``rotary_axis``: u, a, the joint θ) W turns with the
    table and the transform is dynamic: ``p_base = Rot(u, θ) p_workpiece + a``
    (:func:`rotary_transform`), on ``/tf`` at the stamp of every published cloud.
``base_frame -> tool_frame``
    the machine's, moving with the axes (e.g. robot_state_publisher from the axes'
    JointState): not published by iabc_ros.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..core.errors import IabcError
from ..core.geometry import matrix_to_quaternion_xyzw, matrix_to_urdf_rpy
from ..core.types import HandEye

__all__ = ["StaticTransform", "TF_HAND_EYES", "FRAME_PARAMS", "tf_hand_eye_choice",
           "tf_hand_eye", "hand_eye_transform", "calibration_transforms",
           "frames_from_params"]

#: the hand-eyes a calibration holds: iteration 0 (Kernel 1 on the raw points) and IABC's
TF_HAND_EYES = ("traditional", "final")
#: calibration.yaml ``frames`` key -> node parameter
FRAME_PARAMS = {"base": "base_frame", "tool": "tool_frame", "sensor": "sensor_frame",
                "workpiece": "workpiece_frame"}


@dataclass(frozen=True)
class StaticTransform:
    """``parent_T_child`` in SI: maps child coordinates into the parent frame."""

    parent: str
    child: str
    translation_m: tuple[float, float, float]
    quaternion_xyzw: tuple[float, float, float, float]

    @property
    def rotation(self) -> np.ndarray:
        from ..core.geometry import quaternion_xyzw_to_matrix

        return quaternion_xyzw_to_matrix(np.array(self.quaternion_xyzw))

    @property
    def urdf_rpy(self) -> np.ndarray:
        """(roll, pitch, yaw) of URDF ``<origin rpy>`` (not the XYZ Euler angles)."""
        return matrix_to_urdf_rpy(self.rotation)

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous, metres."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation_m
        return m


def tf_hand_eye_choice(calibration: Any) -> str:
    """``traditional`` or ``final``: the hand-eye a calibration puts under the TF names
    (``frames.tf_hand_eye`` of its calibration.yaml; ``traditional`` when absent)."""
    frames = getattr(calibration, "frames", None) or {}
    which = str(frames.get("tf_hand_eye") or "traditional")
    if which not in TF_HAND_EYES:
        raise IabcError(f"calibration.yaml frames.tf_hand_eye must be traditional or final, "
                        f"got {which!r}")
    return which


def tf_hand_eye(calibration: Any, which: str | None = None) -> HandEye:
    """The hand-eye for TF (``which`` None = the calibration's choice)."""
    which = which or tf_hand_eye_choice(calibration)
    if which not in TF_HAND_EYES:
        raise IabcError(f"hand-eye must be traditional or final, got {which!r}")
    return calibration.hand_eye_for(which == "traditional")


def hand_eye_transform(hand_eye: HandEye, parent: str, child: str) -> StaticTransform:
    """``parent_T_child`` of a hand-eye (mm, XYZ Euler) in metres and a unit quaternion."""
    t = np.asarray(hand_eye.translation, dtype=np.float64) * 1e-3
    q = matrix_to_quaternion_xyzw(hand_eye.rotation)
    return StaticTransform(parent, child, tuple(float(v) for v in t),
                           tuple(float(v) for v in q))


def calibration_transforms(calibration: Any, frames: Mapping[str, str],
                           which: str | None = None,
                           rotary: bool = False) -> list[StaticTransform]:
    """[tool -> sensor (the TF hand-eye), base -> workpiece (identity; left out when the
    two frames have the same name, or with a rotary axis: then it is dynamic,
    :func:`rotary_transform`)] for ``frames`` (keys ``base``, ``tool``, ``sensor``,
    ``workpiece``)."""
    out = [hand_eye_transform(tf_hand_eye(calibration, which), frames["tool"],
                              frames["sensor"])]
    if frames["base"] != frames["workpiece"] and not rotary:
        out.append(StaticTransform(frames["base"], frames["workpiece"], (0.0, 0.0, 0.0),
                                   (0.0, 0.0, 0.0, 1.0)))
    return out


def rotary_transform(direction: np.ndarray, origin_mm: np.ndarray, theta: float,
                     parent: str, child: str) -> StaticTransform:
    """base -> workpiece of a rotary table at the angle θ (rad): the rotation by θ about
    the unit axis u (in base) at W's origin a (mm), ``p_base = Rot(u, θ) p_workpiece + a``
    — the inverse of ``core.rotary``'s ``P_W = Rot(u, θ)ᵀ (P_B − a)``. Metres, xyzw."""
    u = np.asarray(direction, dtype=np.float64).reshape(3)
    u = u / np.linalg.norm(u)
    h = 0.5 * float(theta)
    q = (*(float(v) for v in np.sin(h) * u), float(np.cos(h)))
    t = tuple(float(v) for v in np.asarray(origin_mm, dtype=np.float64).reshape(3) * 1e-3)
    return StaticTransform(parent, child, t, q)


def frames_from_params(params: Mapping[str, Any]) -> dict[str, str]:
    """{base, tool, sensor, workpiece} from the nodes' frame parameters."""
    return {k: str(params[p]) for k, p in FRAME_PARAMS.items()}
