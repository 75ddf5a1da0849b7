# Manifest of `iabc demo`: what a cell operator knows without any simulator truth —
# which bag is the calibration scan, the certified sizes of the artifacts (SI units), and
# for the flat plates the plane they were certified at (a point and the unit normal,
# workpiece frame, metres), against which `iabc demo` measures the offset along the normal.
# Written by scripts/make_bags.py.
calibration:
  bags: [calibration]
  sphere_radius_m: 0.0099969
  sphere_center_m: [0.0, 0.0, 0.0]
  emitter_z_m: 0.080
verification:
  - {name: big_sphere_pos1, bag: big_sphere_pos1, artifact: "sphere:0.0127075"}
  - {name: big_sphere_pos2, bag: big_sphere_pos2, artifact: "sphere:0.0127075"}
  - {name: pin_gauge_pos1, bag: pin_gauge_pos1, artifact: "cylinder:0.009"}
  - {name: pin_gauge_pos2, bag: pin_gauge_pos2, artifact: "cylinder:0.009"}
  - {name: step_gauge_pos1, bag: step_gauge_pos1, artifact: "step:0.010"}
  - {name: step_gauge_pos2, bag: step_gauge_pos2, artifact: "step:0.010"}
  - {name: plate_flat, bag: plate_flat, artifact: plane, plane_m: [0.1, 0.0, 0.0, -0.0209984565340338, -0.0119970661628139, 0.999707524842478]}
  - {name: plate_tilt_y, bag: plate_tilt_y, artifact: plane, plane_m: [0.1, 0.0, 0.0, 0.546841468305794, 0.00971323450951313, 0.837179826331551]}
  - {name: plate_tilt_x, bag: plate_tilt_x, artifact: plane, plane_m: [0.1, 0.0, 0.0, 0.00242332136072161, -0.574162620934203, 0.818737694402517]}
