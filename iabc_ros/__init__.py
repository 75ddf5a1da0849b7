"""iabc_ros — IABC hand-eye and laser-line sensor error calibration for ROS 2 measuring cells."""

__version__ = "0.1.0"
