# Manifest of `iabc demo`: what a cell operator knows without any simulator truth —
# which bag is the calibration scan, the certified sizes of the artifacts (SI units).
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
