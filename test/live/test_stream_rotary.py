"""The live stream with a rotary calibration: the table angle travels with the axes in the
encoder samples, is interpolated at each profile like them, and the clouds equal the
offline compensation into the turning frame W (``app.rotary``) of the same bag."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures_rotary import quick_iabc_calibration
from fixtures_stream import bag_messages

from iabc_ros.app.rotary import compensate_cell_points_turning, rotary_for_points
from iabc_ros.core.rotary import RotaryAxis
from iabc_ros.core.sync import synchronise
from iabc_ros.io.bag import read_cell_bag
from iabc_ros.io.cloud import output_clouds
from iabc_ros.io.joints import AxisError, AxisMapper
from iabc_ros.io.rotary import read_rotary_track
from iabc_ros.live.stream import StreamCompensator, default_context_profiles
from iabc_ros.sim.errorfield import DefaultField
from iabc_ros.sim.turntable import rotary_scenario, write_rotary_bag


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture(scope="module")
def rotary_bag(tmp_path_factory):
    s = rotary_scenario(seed=4, error_field=DefaultField(), station_angles=(0.0, 2.5))
    scan, enc, theta, _ = s.run()
    bag = write_rotary_bag(tmp_path_factory.mktemp("rot") / "bag", scan, enc, theta)
    # the true axis: what is compared here is the stream against the offline path
    return bag, RotaryAxis("c", s.table.direction, s.table.origin)


def test_mapper_reads_the_rotary_joint_after_the_axes():
    m = AxisMapper(("x", "y", "z"), extra=("c",))
    assert m.positions(["c", "z", "y", "x"], [0.5, 3.0, 2.0, 1.0]) == (1.0, 2.0, 3.0, 0.5)
    with pytest.raises(AxisError, match="joint 'c' is not among.*set rotary_axis"):
        m.positions(["x", "y", "z"], [1.0, 2.0, 3.0])
    with pytest.raises(AxisError, match="extra joints"):
        AxisMapper(("x", "y", "z"), extra=("z",))


def test_stream_with_the_table_angle_equals_the_offline_turning_frame(rotary_bag):
    bag, axis = rotary_bag
    cal = quick_iabc_calibration()
    scan, enc, _ = read_cell_bag(bag)
    pts, th, dropped = rotary_for_points(synchronise(scan, enc), read_rotary_track(bag, "c"))
    assert dropped == 0
    ref = list(output_clouds(pts.scan, compensate_cell_points_turning(pts, th, cal, axis)))

    clock = _Clock()
    comp = StreamCompensator(None, context_profiles=default_context_profiles(), clock=clock,
                             max_block=17)
    comp.compensate = lambda p: compensate_cell_points_turning(p, comp.own_extra[:, 0], cal, axis)
    mapper = AxisMapper(("x", "y", "z"), extra=("c",))
    outs = []
    for k, (kind, m) in enumerate(bag_messages(bag)):
        clock.t += 1e-4
        if kind == "profile":
            comp.push_profile(m)
        else:
            comp.push_encoder(m.stamp_ns, mapper.positions(m.name, m.position))
        if k % 7 == 0:
            outs += comp.process()
    for _ in range(3):
        outs += comp.process()
        clock.t += 10.0
    outs += comp.process(flush=True)
    assert comp.counts["errors"] == 0, comp.last_error
    assert len(outs) == len(ref) == pts.scan.n_profiles
    worst = 0.0
    for o, (stamp, h, w, xyz) in zip(outs, ref):
        assert (o.stamp_ns, o.height, o.width) == (stamp, h, w)
        fin = np.isfinite(xyz)
        assert np.array_equal(fin, np.isfinite(o.xyz))
        worst = max(worst, float(np.max(np.abs(o.xyz[fin].astype(np.float64) - xyz[fin]),
                                        initial=0.0)))
    # While the table turns the normals run block by block of table angle, the blocks
    # counted from the first profile a call is given, and a block's laser plane is the one
    # of its middle angle: a stream block starts its angle blocks elsewhere than the whole
    # scan, which moves a point by a float32 unit in the last place (3.7e-9 m at 40 mm from
    # W's origin). A micrometre is 1e-6 m.
    assert worst <= 1e-8
    # and the table angle matters: without it the same clouds are in B, not W
    P_B = compensate_cell_points_turning(pts, np.zeros_like(th), cal, axis)
    P_W = np.concatenate([xyz for *_, xyz in ref])
    assert np.nanmax(np.abs(np.concatenate([c for *_, c in output_clouds(pts.scan, P_B)]) - P_W)) > 1e-3
