"""iabc_ros — IABC hand-eye and laser-line sensor error calibration for ROS 2 measuring cells."""

import os as _os

# HistGradientBoosting's OpenMP threads spin-wait between parallel regions by default; on a
# cell PC where the nodes, a bag player and DDS share the cores, spinning made model fits up
# to 100x slower (measured on a 2-core machine). Passive waiting costs nothing measurable
# when the cores are free. Set before scikit-learn loads its OpenMP runtime; a user's own
# setting wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
