"""The synthetic measuring cell: artifacts (:mod:`.scene`), the laser-line sensor and one scan
(:mod:`.scanner`), the systematic error field (:mod:`.errorfield`), and the named scenarios
with their truth files (:mod:`.scenarios`). The motion paths are :mod:`iabc_ros.plan.paths`."""

from ..core.errors import SimulationError
from ..plan.paths import CALIBRATION_SPHERE_RADIUS, default_hand_eye, nominal_hand_eye
from .scanner import SimConfig, incidence_features, pixel_directions, simulate_scan
from .scenarios import (Scenario, artifacts_from_truth, bundled_scenarios, calibration_scenario,
                        error_field_from_truth, hand_eye_from_truth, load_truth, simulate_plan,
                        verification_scenarios, write_simulation)
from .scene import BIG_SPHERE_RADIUS, Box, Cylinder, Plate, Sphere, StepGauge

__all__ = [
    "Sphere",
    "Cylinder",
    "Box",
    "Plate",
    "StepGauge",
    "SimConfig",
    "simulate_scan",
    "pixel_directions",
    "incidence_features",
    "Scenario",
    "calibration_scenario",
    "verification_scenarios",
    "bundled_scenarios",
    "simulate_plan",
    "write_simulation",
    "load_truth",
    "hand_eye_from_truth",
    "error_field_from_truth",
    "artifacts_from_truth",
    "default_hand_eye",
    "nominal_hand_eye",
    "CALIBRATION_SPHERE_RADIUS",
    "BIG_SPHERE_RADIUS",
    "SimulationError",
]
