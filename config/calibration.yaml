# Parameters of /iabc_calibration (executable calibration_node), every one with its default
# (SI units: metres, radians, seconds). Installed to share/iabc_ros/config/calibration.yaml,
# the default params_file of launch/calibration.launch.py; or
#   ros2 run iabc_ros calibration_node --ros-args --params-file <this file>
# Generated from iabc_ros/app/settings.py (python -m iabc_ros.nodes.paramfile config/);
# test/test_config.py checks that it equals the schema. Copy it and edit the copy.
# Input QoS the standard way (read-only, see docs/RELIABILITY.md), e.g.:
#   qos_overrides:
#     /lds/profile:
#       subscription:
#         depth: 20000
iabc_calibration:
  ros__parameters:
    # sensor_msgs/PointCloud2 laser profiles in the sensor frame (x, z in metres)
    # [read-only: read at start-up]
    profile_topic: "/lds/profile"
    # sensor_msgs/JointState axis positions (metres) [read-only: read at start-up]
    encoder_topic: "/axes/joint_states"
    # joint names of the X, Y, Z axes in the JointState [3 different names]
    axis_names: ["x", "y", "z"]
    # seconds added to every profile stamp for the pose lookup (drivers that stamp on
    # receipt); NaN = the calibration's time_offset_s when compensating, 0 when calibrating
    # [NaN or finite, |offset| <= 10 s]
    profile_time_offset: .nan
    # largest gap (s) between the two encoder samples bracketing a profile; profiles across
    # a longer gap are dropped and counted [> 0]
    max_encoder_gap: 0.02
    # joint name of the rotary table's axis in the JointState (radians, right-handed about
    # the axis direction); empty = none: a 3-axis cell, or the joint a rotary calibration
    # names
    rotary_axis: ""
    # calibration sphere radius in metres (e.g. 0.0099969); 0 = not set, ~/calibrate refuses
    # until it is [0 < r <= 1 m]
    sphere_radius: 0.0
    # calibration sphere centre in the workpiece frame, metres [x, y, z] [3 finite values]
    sphere_center: [0.0, 0.0, 0.0]
    # z of the virtual emission point z_L of the laser fan in the sensor frame, metres
    # (LJ-V7060: 0.080) [> 0, <= 1 m]
    emitter_z: 0.08
    # AutoML candidates: fast (ray-constrained trend + trees) or paper (the paper's 108
    # candidates) [fast | paper]
    preset: "fast"
    # AutoML search: halving (successive halving on growing subsamples, the finalists
    # cross-validated on all points), exhaustive (every candidate on all points), auto = the
    # preset's default (halving) [auto | exhaustive | halving]
    search: "auto"
    # AutoML candidates of IABC iterations >= 2: all, finalists (those that reached the last
    # round of iteration 1), auto = the preset's default (finalists for both) [auto | all |
    # finalists]
    later_candidates: "auto"
    # at most this many finalists carried into the later iterations (0 = all) [>= 0]
    max_carried: 0
    # random subsample used for training [>= 1000]
    max_points: 250000
    # cross-validation folds [>= 2]
    cv_folds: 3
    # IABC iterations at most [>= 0]
    max_iterations: 5
    # an IABC iteration must lower the sphere RMSE by this fraction for the iteration to go
    # on [0 <= f < 1]
    min_improvement: 0.01
    # random seed (same seed, same data -> same numbers) [>= 0]
    seed: 0
    # parallel worker processes: AutoML candidates (calibrate), windows of a bag
    # (compensate, verify); -1 = all cores [>= 1 or -1]
    workers: 1
    # Dask scheduler address (e.g. tcp://10.0.0.5:8786) for Kernel 2 (calibrate), the
    # windows of a bag or a fleet of bags (compensate, verify: bags, outputs and spools on a
    # filesystem the workers share); empty = local
    dask_scheduler: ""
    # Kernel 1 residual: tls or lls [tls | lls]
    residual: "tls"
    # Kernel 1 loss: linear or huber [linear | huber]
    loss: "linear"
    # Kernel 1 solver: trf or lm [trf | lm]
    method: "trf"
    # also solve the constant profile-stamp offset (s, tool position at stamp + offset; the
    # time offset is the starting value); needs a path that reverses direction
    estimate_time_offset: false
    # what the error model does with features outside its trained range: clip to the range,
    # zero = no correction there, nan = drop the point [clip | zero | nan]
    policy: "clip"
    # Kernel 2's cross-validation folds: blocks (whole blocks of 50 profiles per fold: a
    # model is scored on profiles it has not seen, so it cannot win by memorising
    # neighbours) or random (points, the paper's KFold) [blocks | random]
    cv_groups: "blocks"
    # drop Kernel-2 training targets more than this many robust sigmas off a quick model
    # (spikes, multiple reflections, dust); 0 = keep all [>= 0]
    trim_sigma: 6.0
    # points whose features the calibration has not seen (outside the model's support):
    # profile = a profile mostly outside is not corrected, point = each such point is not
    # corrected, none = the model everywhere; empty = the calibration's (profile) ['' |
    # profile | point | none]
    support_policy: ""
    # |alpha|, |beta| beyond this (rad) get the policy too (the paper trusts the model up to
    # 0.7); 0 = no limit [0 <= a <= pi]
    max_angle: 0.0
    # the table near normal incidence (|alpha| <= 0.2 rad) where the scan did not show that
    # part of the laser line at that angle: line = interpolated along the line between the
    # places it showed (no structure the sphere never showed there), layers = that, and the
    # table between the scan's depth layers interpolated along d_SZ, model = the model's own
    # values [line | layers | model]
    unseen_fill: "layers"
    # tabulate the error model on a 4-D grid after calibrating (the fast compensation path)
    tabulate: true
    # TF frame of the workpiece: frame_id of the compensated clouds (and of the calibration
    # node's sphere marker and capture cloud)
    workpiece_frame: "workpiece"
    # TF frame of the robot base (the axes' frame B)
    base_frame: "base"
    # TF frame of the tool flange (moved by the axes, parallel to B)
    tool_frame: "tool"
    # TF frame of the laser-line sensor (the profiles' frame S)
    sensor_frame: "lds"
    # where calibrations (calibration_<time>/, latest -> newest) and saved captures
    # (capture_<time>/) go; empty = $ROS_HOME/iabc (~/.ros/iabc)
    output_dir: ""
    # the hand-eye calibration directory ~/calibrate_axis measures the table's sphere
    # stations with; empty = <output_dir>/latest (the newest ~/calibrate)
    axis_calibration: ""
    # optional [tx, ty, tz (m), a, b, c (rad)] tool_T_lds guess: at stop_capture the buffer
    # is shown (marker + cloud) with it before any calibration [empty or 6 finite values]
    # preview_hand_eye: []  (default; a params file cannot hold an empty list)
    # at most this many points on ~/capture_cloud (random subsample) [>= 0]
    capture_cloud_max_points: 200000
    # buffer limit (valid points); further profiles are dropped and counted [>= 1]
    max_capture_points: 50000000
    # rosbag2 storage of ~/save_capture (mcap: Jazzy's default) [sqlite3 | mcap]
    capture_storage: "mcap"
    # spool the capture to disk as it is buffered (recovered after a crash) [read-only: read
    # at start-up]
    spool: true
    # directory of the capture spool <node name>.spool; empty = <output_dir>/spool
    # [read-only: read at start-up]
    spool_dir: ""
    # input QoS: auto (RELIABLE, BEST_EFFORT while a best-effort publisher is on the topic),
    # reliable, best_effort [auto | reliable | best_effort; read-only: read at start-up]
    qos_reliability: "auto"
    # input queue depth of both topics (messages); 1000 gives a much lower latency under
    # overload but loses encoder samples when a bag is played with iabc play --fast
    # (docs/RELIABILITY.md) [>= 10; read-only: read at start-up]
    qos_depth: 10000
    # ~/status and /diagnostics rate (Hz) [> 0; read-only: read at start-up]
    status_rate: 1.0
