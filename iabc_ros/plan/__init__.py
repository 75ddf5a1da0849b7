"""Motion paths and calibration path planning: :mod:`.paths` (the tool trajectories the
planner exports and the simulator drives) and :mod:`.planning` (paper Fig. 7 path, waypoints,
G-code)."""

from .paths import (CALIBRATION_SPHERE_RADIUS, PathBuilder, Trajectory, calibration_path,
                    default_hand_eye, laser_axes_in_workpiece, nominal_hand_eye, straight_sweeps)
from .planning import (CalibrationPlan, PlanningError, SensorRange, Waypoints, load_waypoints,
                       plan_calibration_path)

__all__ = [
    "Trajectory",
    "PathBuilder",
    "calibration_path",
    "straight_sweeps",
    "laser_axes_in_workpiece",
    "default_hand_eye",
    "nominal_hand_eye",
    "CALIBRATION_SPHERE_RADIUS",
    "PlanningError",
    "SensorRange",
    "Waypoints",
    "CalibrationPlan",
    "plan_calibration_path",
    "load_waypoints",
]
