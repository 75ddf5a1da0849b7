"""The synthetic cell's artifacts: ray casting against boxes, step gauges and pin gauges."""

import numpy as np

from iabc_ros.sim import Cylinder, StepGauge


def test_box_and_cylinder_caps_ray_cast():
    # a ray straight down onto an axis-aligned step gauge top and a vertical pin's end cap
    g = StepGauge(origin=(0, 0, 0))
    O = np.array([[4.5, 0.0, 100.0], [-4.5, 0.0, 100.0], [50.0, 50.0, 100.0]])
    D = np.tile([0.0, 0.0, -1.0], (3, 1))
    t, n = g.intersect(O, D)
    np.testing.assert_allclose(100.0 - t[:2], [20.0, 10.0])
    np.testing.assert_allclose(n[:2], [[0, 0, 1], [0, 0, 1]])
    assert np.isinf(t[2])
    c = Cylinder((0, 0, 0), (0, 0, 1), 4.5, 50.0)
    t, n = c.intersect(np.array([[1.0, 1.0, 100.0]]), np.array([[0.0, 0.0, -1.0]]))
    np.testing.assert_allclose(100.0 - t, [25.0])
    np.testing.assert_allclose(n, [[0, 0, 1]])
