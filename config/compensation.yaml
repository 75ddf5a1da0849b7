# Parameters of /iabc_compensation (executable compensation_node), every one with its default
# (SI units: metres, radians, seconds). Installed to share/iabc_ros/config/compensation.yaml,
# the default params_file of launch/compensation.launch.py; or
#   ros2 run iabc_ros compensation_node --ros-args --params-file <this file>
# Generated from iabc_ros/app/settings.py (python -m iabc_ros.nodes.paramfile config/);
# test/test_config.py checks that it equals the schema. Copy it and edit the copy.
# Input QoS the standard way (read-only, see docs/RELIABILITY.md), e.g.:
#   qos_overrides:
#     /lds/profile:
#       subscription:
#         depth: 20000
iabc_compensation:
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
    # points whose features the calibration has not seen (outside the model's support):
    # profile = a profile mostly outside is not corrected, point = each such point is not
    # corrected, none = the model everywhere; empty = the calibration's (profile) ['' |
    # profile | point | none]
    support_policy: ""
    # calibration directory (written by iabc calibrate / the calibration node); empty = none
    # yet
    calibration: ""
    # compensated clouds (sensor_msgs/PointCloud2, x y z float32 metres) [read-only: read at
    # start-up]
    output_topic: "/iabc/points"
    # TF frame of the workpiece: frame_id of the compensated clouds (and of the calibration
    # node's sphere marker and capture cloud)
    workpiece_frame: "workpiece"
    # TF frame of the robot base (the axes' frame B)
    base_frame: "base"
    # TF frame of the tool flange (moved by the axes, parallel to B)
    tool_frame: "tool"
    # TF frame of the laser-line sensor (the profiles' frame S)
    sensor_frame: "lds"
    # true: the final hand-eye + the error model (IABC); false: the final hand-eye only
    # (also the compensation node's ~/set_error_model)
    use_error_model: true
    # the iteration-0 (traditional) hand-eye without error model (overrides use_error_model)
    traditional: false
    # threads for the normals and the model lookup (the compiled kernels release the GIL;
    # the result does not depend on it) [>= 1]
    threads: 2
    # predict with the error model itself instead of its tabulation (error_table.npz, the
    # fast default; see docs/PERFORMANCE.md for its error vs the model)
    exact_model: false
    # normal estimation for the error model: organised (profile grid + separable 1-D
    # geometric refits), organised-2d (2-D height-field refit, ~1.4x the time), open3d (the
    # paper's KD-tree path); empty = organised ['' | organised | organised-2d | open3d]
    normals: ""
    # neighbouring profiles on each side needed by the normals; -1 = the organised normals'
    # half window (2) [>= -1; read-only: read at start-up]
    context_profiles: -1
    # seconds without profiles or encoders after which the profiles the encoder samples
    # cover are decided and, if none waits for a later encoder sample, the scan is finished
    # like the end of an offline scan [> 0]
    flush_timeout: 0.5
    # seconds without input after which profiles newer than the last encoder sample stop
    # waiting for it (dropped and counted as outside, like offline) and the scan is
    # finished; 0 = wait until encoder samples come, ~/flush, a new scan or
    # max_pending_profiles [>= 0]
    encoder_wait: 10.0
    # profiles compensated together at most [>= 1]
    max_block_profiles: 200
    # profiles waiting for compensation beyond which the oldest are not published (counted
    # as overload drops) [>= 1]
    max_backlog_profiles: 5000
    # profiles waiting for an encoder sample newer than their stamp beyond which the oldest
    # are decided without one (dropped and counted as outside / gap): bounds the memory when
    # the encoder stream stalls or lags [>= 1; read-only: read at start-up]
    max_pending_profiles: 20000
    # seconds: a profile whose cloud would be published later than this after it arrived is
    # not computed (overload drop; it still serves as a neighbour); 0 = no limit (e.g. to
    # play a bag faster than real time) [>= 0]
    max_latency: 2.0
    # seconds: a profile whose header stamp is older than the node clock minus this when its
    # turn comes is not computed (stale drop; it still serves as a neighbour). Needs stamps
    # on the node's clock: synchronised clocks live, use_sim_time:=true with a bag played
    # with --clock. 0 (default) = off [>= 0]
    max_age: 0.0
    # output queue depth (messages) [>= 1; read-only: read at start-up]
    output_depth: 1000
    # input QoS: auto (RELIABLE, BEST_EFFORT while a best-effort publisher is on the topic),
    # reliable, best_effort [auto | reliable | best_effort; read-only: read at start-up]
    qos_reliability: "auto"
    # input queue depth of both topics (messages); 1000 gives a much lower latency under
    # overload but loses encoder samples when a bag is played with iabc play --fast
    # (docs/RELIABILITY.md) [>= 10; read-only: read at start-up]
    qos_depth: 10000
    # ~/status and /diagnostics rate (Hz) [> 0; read-only: read at start-up]
    status_rate: 1.0
