schema: iabc_ros/simulation_truth/1
units: 'SI: metres, radians, seconds; stamps int ns'
seed: 20230
hand_eye:
  frame: tool_T_lds (P_tool = t + Rx(a) Ry(b) Rz(c) P_lds)
  translation_m: [0.002345, -0.001234, -0.13]
  euler_xyz_rad: [0.012, -0.021, 0.035]
  quaternion_xyzw: [0.00581498064692987, -0.0106029985776163, 0.0174348383715027, 0.999774869074132]
  matrix_m:
  - [0.999167205664245, -0.034985138963452, -0.0209984565340338, 0.002345]
  - [0.0347385140373389, 0.999324424822071, -0.0119970661628139, -0.001234]
  - [0.0214039895248844, 0.0112576198969978, 0.999707524842478, -0.13]
  - [0.0, 0.0, 0.0, 1.0]
error_field:
  kind: default
  seed: 0
  scale: 1.0
  off_ray_scale: 0.0
  coefficients_um: [12.0, -160.0, 5.0, -40.0, 8.0, 14.0, 13.0, 14.0, 12.0, 11.0, 7.0, 8.0, 7.0]
  units: inputs x_s, dsz mm, alpha, beta rad; output mm; coefficients um
profile_topic: /lds/profile
encoder_topic: /axes/joint_states
axis_names: [x, y, z]
bags: [calibration, big_sphere_pos1, pin_gauge_pos1, step_gauge_pos1, big_sphere_pos2, pin_gauge_pos2,
  step_gauge_pos2, plate_flat, plate_tilt_y, plate_tilt_x]
scenarios:
- scenario: calibration
  description: calibration sphere r=9.9969 mm at the workpiece origin, 5x5 arc sweeps + 5x5 lengthwise
    sweeps
  seed: 20230
  hand_eye:
    frame: tool_T_lds (P_tool = t + Rx(a) Ry(b) Rz(c) P_lds)
    translation_m: [0.002345, -0.001234, -0.13]
    euler_xyz_rad: [0.012, -0.021, 0.035]
    quaternion_xyzw: [0.00581498064692987, -0.0106029985776163, 0.0174348383715027, 0.999774869074132]
    matrix_m:
    - [0.999167205664245, -0.034985138963452, -0.0209984565340338, 0.002345]
    - [0.0347385140373389, 0.999324424822071, -0.0119970661628139, -0.001234]
    - [0.0214039895248844, 0.0112576198969978, 0.999707524842478, -0.13]
    - [0.0, 0.0, 0.0, 1.0]
  error_field:
    kind: default
    seed: 0
    scale: 1.0
    off_ray_scale: 0.0
    coefficients_um: [12.0, -160.0, 5.0, -40.0, 8.0, 14.0, 13.0, 14.0, 12.0, 11.0, 7.0, 8.0, 7.0]
    units: inputs x_s, dsz mm, alpha, beta rad; output mm; coefficients um
  sensor:
    emitter_z_m: 0.08
    n_pixels: 128
    half_width_ref_m: 0.0075
    z_range_m: [-0.008, 0.008]
    noise_z_m: 1.5e-06
    noise_x_m: 5.0e-07
    dropout_base: 0.0005
    dropout_start_rad: 0.785398163397448
    dropout_full_rad: 1.30899693899575
    spike_fraction: 0.0001
    spike_range_m: [5.0e-05, 0.0005]
    profile_rate_hz: 200.0
    encoder_rate_hz: 500.0
    encoder_jitter_s: 0.0
    encoder_noise_m: 0.0
    stamp_latency_s: 0.0
    record_transitions: false
    epoch_ns: 1700000000000000000
    frame_id: lds
    seed: 20230
  artifacts:
  - kind: sphere
    name: calibration_sphere
    center_m: [0.0, 0.0, 0.0]
    radius_m: 0.0099969
    nominal: {radius_m: 0.0099969}
  path:
    name: calibration
    duration_s: 21.0112955635516
    n_sweeps: 50
    n_segments: 202
    kind: calibration
    n_x: 5
    n_z: 5
    x_span_m: 0.026
    y_span_m: 0.02
    arc_radius_m: 0.0125
    crown_depths_m: [0.007, -0.006]
    record_half_width_m: 0.0085
    speed_m_s: 0.06
    unidirectional: false
    sweep_direction: [0.0, 1.0, 0.0]
    laser_line_direction: [1.0, 0.0, 0.0]
    lengthwise: [5, 5]
    lengthwise_beta_rad: 0.6
    lengthwise_reach_m: 0.0085
  counts: {profiles: 2976, rays: 380928, hits: 247352, in_range: 227069, dropped_incidence: 20080, spikes: 16,
    spikes_out_of_range: 0, points: 206893}
  start_ns: 1700000000199640125
  feature_ranges:
    x_s_m: [-0.00824816011632118, 0.00824826791364112]
    dsz_m: [0.072789914233848, 0.087999795083031]
    alpha_rad: [-1.29968560393869, 1.29460241837862]
    beta_rad: [-1.29480512221422, 1.27672663416769]
  bag: calibration
  storage: sqlite3
  bag_bytes: 6743125
- scenario: big_sphere_pos1
  description: big sphere r=12.7075 mm, turntable position 1
  seed: 2023001
  hand_eye:
    frame: tool_T_lds (P_tool = t + Rx(a) Ry(b) Rz(c) P_lds)
    translation_m: [0.002345, -0.001234, -0.13]
    euler_xyz_rad: [0.012, -0.021, 0.035]
    quaternion_xyzw: [0.00581498064692987, -0.0106029985776163, 0.0174348383715027, 0.999774869074132]
    matrix_m:
    - [0.999167205664245, -0.034985138963452, -0.0209984565340338, 0.002345]
    - [0.0347385140373389, 0.999324424822071, -0.0119970661628139, -0.001234]
    - [0.0214039895248844, 0.0112576198969978, 0.999707524842478, -0.13]
    - [0.0, 0.0, 0.0, 1.0]
  error_field:
    kind: default
    seed: 0
    scale: 1.0
    off_ray_scale: 0.0
    coefficients_um: [12.0, -160.0, 5.0, -40.0, 8.0, 14.0, 13.0, 14.0, 12.0, 11.0, 7.0, 8.0, 7.0]
    units: inputs x_s, dsz mm, alpha, beta rad; output mm; coefficients um
  sensor:
    emitter_z_m: 0.08
    n_pixels: 128
    half_width_ref_m: 0.0075
    z_range_m: [-0.008, 0.008]
    noise_z_m: 1.5e-06
    noise_x_m: 5.0e-07
    dropout_base: 0.0005
    dropout_start_rad: 0.785398163397448
    dropout_full_rad: 1.30899693899575
    spike_fraction: 0.0001
    spike_range_m: [5.0e-05, 0.0005]
    profile_rate_hz: 200.0
    encoder_rate_hz: 500.0
    encoder_jitter_s: 0.0
    encoder_noise_m: 0.0
    stamp_latency_s: 0.0
    record_transitions: false
    epoch_ns: 1700000000000000000
    frame_id: lds
    seed: 2023001
  artifacts:
  - kind: sphere
    name: big_sphere_pos1
    center_m: [0.035, 0.055, 0.005]
    radius_m: 0.0127075
    nominal: {radius_m: 0.0127075}
  path:
    name: big_sphere_pos1
    duration_s: 3.1665
    n_sweeps: 2
    n_segments: 5
    kind: verification
    sweep_length_m: 0.027415
    sweep_direction: [0.0, 1.0, 0.0]
    speed_m_s: 0.02
  counts: {profiles: 549, rays: 70272, hits: 53554, in_range: 53468, dropped_incidence: 8691, spikes: 3,
    spikes_out_of_range: 0, points: 44777}
  start_ns: 1700000000499744259
  feature_ranges:
    x_s_m: [-0.00786383915370537, 0.00795087907561551]
    dsz_m: [0.0758941318269781, 0.0853899917317136]
    alpha_rad: [-1.28362613870651, 1.28841093531574]
    beta_rad: [-1.29612838454375, 1.3019397206486]
  bag: big_sphere_pos1
  storage: mcap
  bag_bytes: 1141842
- scenario: pin_gauge_pos1
  description: pin gauge d=9.0 mm, turntable position 1
  seed: 2023002
  hand_eye:
    frame: tool_T_lds (P_tool = t + Rx(a) Ry(b) Rz(c) P_lds)
    translation_m: [0.002345, -0.001234, -0.13]
    euler_xyz_rad: [0.012, -0.021, 0.035]
    quaternion_xyzw: [0.00581498064692987, -0.0106029985776163, 0.0174348383715027, 0.999774869074132]
    matrix_m:
    - [0.999167205664245, -0.034985138963452, -0.0209984565340338, 0.002345]
    - [0.0347385140373389, 0.999324424822071, -0.0119970661628139, -0.001234]
    - [0.0214039895248844, 0.0112576198969978, 0.999707524842478, -0.13]
    - [0.0, 0.0, 0.0, 1.0]
  error_field:
    kind: default
    seed: 0
    scale: 1.0
    off_ray_scale: 0.0
    coefficients_um: [12.0, -160.0, 5.0, -40.0, 8.0, 14.0, 13.0, 14.0, 12.0, 11.0, 7.0, 8.0, 7.0]
    units: inputs x_s, dsz mm, alpha, beta rad; output mm; coefficients um
  sensor:
    emitter_z_m: 0.08
    n_pixels: 128
    half_width_ref_m: 0.0075
    z_range_m: [-0.008, 0.008]
    noise_z_m: 1.5e-06
    noise_x_m: 5.0e-07
    dropout_base: 0.0005
    dropout_start_rad: 0.785398163397448
    dropout_full_rad: 1.30899693899575
    spike_fraction: 0.0001
    spike_range_m: [5.0e-05, 0.0005]
    profile_rate_hz: 200.0
    encoder_rate_hz: 500.0
    encoder_jitter_s: 0.0
    encoder_noise_m: 0.0
    stamp_latency_s: 0.0
    record_transitions: false
    epoch_ns: 1700000000000000000
    frame_id: lds
    seed: 2023002
  artifacts:
  - kind: cylinder
    name: pin_gauge_pos1
    axis_point_m: [0.06, 0.015, 0.0]
    axis_dir: [0.0, 1.0, 0.0]
    radius_m: 0.0045
    diameter_m: 0.009
    length_m: 0.05
    nominal: {diameter_m: 0.009}
  path:
    name: pin_gauge_pos1
    duration_s: 2.75
    n_sweeps: 2
    n_segments: 5
    kind: verification
    sweep_length_m: 0.025
    sweep_direction: [0.0, 1.0, 0.0]
    speed_m_s: 0.02
  counts: {profiles: 500, rays: 64000, hits: 37250, in_range: 37250, dropped_incidence: 3983, spikes: 2,
    spikes_out_of_range: 0, points: 33267}
  start_ns: 1700000000109711561
  feature_ranges:
    x_s_m: [-0.00554054660245374, 0.0048434139112973]
    dsz_m: [0.0779706434171333, 0.0810295035614327]
    alpha_rad: [-1.27992765228511, 1.28756889256907]
    beta_rad: [-0.111123160649634, 0.0851449018632682]
  bag: pin_gauge_pos1
  storage: mcap
  bag_bytes: 1031510
- scenario: step_gauge_pos1
  description: step gauge h=10.0 mm, turntable position 1
  seed: 2023003
  hand_eye:
    frame: tool_T_lds (P_tool = t + Rx(a) Ry(b) Rz(c) P_lds)
    translation_m: [0.002345, -0.001234, -0.13]
    euler_xyz_rad: [0.012, -0.021, 0.035]
    quaternion_xyzw: [0.00581498064692987, -0.0106029985776163, 0.0174348383715027, 0.999774869074132]
    matrix_m:
    - [0.999167205664245, -0.034985138963452, -0.0209984565340338, 0.002345]
    - [0.0347385140373389, 0.999324424822071, -0.0119970661628139, -0.001234]
    - [0.0214039895248844, 0.0112576198969978, 0.999707524842478, -0.13]
    - [0.0, 0.0, 0.0, 1.0]
  error_field:
    kind: default
    seed: 0
    scale: 1.0
    off_ray_scale: 0.0
    coefficients_um: [12.0, -160.0, 5.0, -40.0, 8.0, 14.0, 13.0, 14.0, 12.0, 11.0, 7.0, 8.0, 7.0]
    units: inputs x_s, dsz mm, alpha, beta rad; output mm; coefficients um
  sensor:
    emitter_z_m: 0.08
    n_pixels: 128
    half_width_ref_m: 0.0075
    z_range_m: [-0.008, 0.008]
    noise_z_m: 1.5e-06
    noise_x_m: 5.0e-07
    dropout_base: 0.0005
    dropout_start_rad: 0.785398163397448
    dropout_full_rad: 1.30899693899575
    spike_fraction: 0.0001
    spike_range_m: [5.0e-05, 0.0005]
    profile_rate_hz: 200.0
    encoder_rate_hz: 500.0
    encoder_jitter_s: 0.0
    encoder_noise_m: 0.0
    stamp_latency_s: 0.0
    record_transitions: false
    epoch_ns: 1700000000000000000
    frame_id: lds
    seed: 2023003
  artifacts:
  - kind: step
    name: step_gauge_pos1
    origin_m: [0.085, 0.055, -0.01]
    rotation:
    - [1.0, 0.0, 0.0]
    - [0.0, 1.0, 0.0]
    - [0.0, 0.0, 1.0]
    rotation_euler_xyz_rad: [0.0, 0.0, 0.0]
    step_height_m: 0.01
    low_height_m: 0.01
    block_width_m: 0.009
    block_length_m: 0.035
    base_size_m: [0.06, 0.06, 0.008]
    plane_normal: [0.0, 0.0, 1.0]
    upper_plane_offset_m: 0.01
    lower_plane_offset_m: 0.0
    nominal: {height_m: 0.01}
  path:
    name: step_gauge_pos1
    duration_s: 1.7
    n_sweeps: 1
    n_segments: 3
    kind: verification
    sweep_length_m: 0.03
    sweep_direction: [0.0, 1.0, 0.0]
    speed_m_s: 0.02
  counts: {profiles: 300, rays: 38400, hits: 38400, in_range: 38400, dropped_incidence: 616, spikes: 3,
    spikes_out_of_range: 0, points: 37784}
  start_ns: 1700000000278026615
  feature_ranges:
    x_s_m: [-0.00795292394080832, 0.00704525417438195]
    dsz_m: [0.0749949813517177, 0.0849893736342518]
    alpha_rad: [-0.0720698002458926, 0.114883762071286]
    beta_rad: [-0.011260437478694, -0.011260437478694]
  bag: step_gauge_pos1
  storage: mcap
  bag_bytes: 624337
- scenario: big_sphere_pos2
  description: big sphere r=12.7075 mm, turntable position 2
  seed: 2023004
  hand_eye:
    frame: tool_T_lds (P_tool = t + Rx(a) Ry(b) Rz(c) P_lds)
    translation_m: [0.002345, -0.001234, -0.13]
    euler_xyz_rad: [0.012, -0.021, 0.035]
    quaternion_xyzw: [0.00581498064692987, -0.0106029985776163, 0.0174348383715027, 0.999774869074132]
    matrix_m:
    - [0.999167205664245, -0.034985138963452, -0.0209984565340338, 0.002345]
    - [0.0347385140373389, 0.999324424822071, -0.0119970661628139, -0.001234]
    - [0.0214039895248844, 0.0112576198969978, 0.999707524842478, -0.13]
    - [0.0, 0.0, 0.0, 1.0]
  error_field:
    kind: default
    seed: 0
    scale: 1.0
    off_ray_scale: 0.0
    coefficients_um: [12.0, -160.0, 5.0, -40.0, 8.0, 14.0, 13.0, 14.0, 12.0, 11.0, 7.0, 8.0, 7.0]
    units: inputs x_s, dsz mm, alpha, beta rad; output mm; coefficients um
  sensor:
    emitter_z_m: 0.08
    n_pixels: 128
    half_width_ref_m: 0.0075
    z_range_m: [-0.008, 0.008]
    noise_z_m: 1.5e-06
    noise_x_m: 5.0e-07
    dropout_base: 0.0005
    dropout_start_rad: 0.785398163397448
    dropout_full_rad: 1.30899693899575
    spike_fraction: 0.0001
    spike_range_m: [5.0e-05, 0.0005]
    profile_rate_hz: 200.0
    encoder_rate_hz: 500.0
    encoder_jitter_s: 0.0
    encoder_noise_m: 0.0
    stamp_latency_s: 0.0
    record_transitions: false
    epoch_ns: 1700000000000000000
    frame_id: lds
    seed: 2023004
  artifacts:
  - kind: sphere
    name: big_sphere_pos2
    center_m: [0.0364065521886793, 0.0301087655733843, 0.0076896895966552]
    radius_m: 0.0127075
    nominal: {radius_m: 0.0127075}
  path:
    name: big_sphere_pos2
    duration_s: 3.1665
    n_sweeps: 2
    n_segments: 5
    kind: verification
    sweep_length_m: 0.027415
    sweep_direction: [0.0, 1.0, 0.0]
    speed_m_s: 0.02
  counts: {profiles: 549, rays: 70272, hits: 53556, in_range: 53470, dropped_incidence: 8694, spikes: 1,
    spikes_out_of_range: 0, points: 44776}
  start_ns: 1700000000511078665
  feature_ranges:
    x_s_m: [-0.00788836595223461, 0.00789855772812792]
    dsz_m: [0.0758941341569022, 0.0854205798314639]
    alpha_rad: [-1.28670791696309, 1.2998060740041]
    beta_rad: [-1.30585067064332, 1.286002282301]
  bag: big_sphere_pos2
  storage: mcap
  bag_bytes: 1141842
- scenario: pin_gauge_pos2
  description: pin gauge d=9.0 mm, turntable position 2
  seed: 2023005
  hand_eye:
    frame: tool_T_lds (P_tool = t + Rx(a) Ry(b) Rz(c) P_lds)
    translation_m: [0.002345, -0.001234, -0.13]
    euler_xyz_rad: [0.012, -0.021, 0.035]
    quaternion_xyzw: [0.00581498064692987, -0.0106029985776163, 0.0174348383715027, 0.999774869074132]
    matrix_m:
    - [0.999167205664245, -0.034985138963452, -0.0209984565340338, 0.002345]
    - [0.0347385140373389, 0.999324424822071, -0.0119970661628139, -0.001234]
    - [0.0214039895248844, 0.0112576198969978, 0.999707524842478, -0.13]
    - [0.0, 0.0, 0.0, 1.0]
  error_field:
    kind: default
    seed: 0
    scale: 1.0
    off_ray_scale: 0.0
    coefficients_um: [12.0, -160.0, 5.0, -40.0, 8.0, 14.0, 13.0, 14.0, 12.0, 11.0, 7.0, 8.0, 7.0]
    units: inputs x_s, dsz mm, alpha, beta rad; output mm; coefficients um
  sensor:
    emitter_z_m: 0.08
    n_pixels: 128
    half_width_ref_m: 0.0075
    z_range_m: [-0.008, 0.008]
    noise_z_m: 1.5e-06
    noise_x_m: 5.0e-07
    dropout_base: 0.0005
    dropout_start_rad: 0.785398163397448
    dropout_full_rad: 1.30899693899575
    spike_fraction: 0.0001
    spike_range_m: [5.0e-05, 0.0005]
    profile_rate_hz: 200.0
    encoder_rate_hz: 500.0
    encoder_jitter_s: 0.0
    encoder_noise_m: 0.0
    stamp_latency_s: 0.0
    record_transitions: false
    epoch_ns: 1700000000000000000
    frame_id: lds
    seed: 2023005
  artifacts:
  - kind: cylinder
    name: pin_gauge_pos2
    axis_point_m: [0.0783043824970486, 0.0138586326221948, -0.00749270133889097]
    axis_dir: [-0.554032293222323, 0.791240115236224, 0.258819045102521]
    radius_m: 0.0045
    diameter_m: 0.009
    length_m: 0.05
    nominal: {diameter_m: 0.009}
  path:
    name: pin_gauge_pos2
    duration_s: 2.75
    n_sweeps: 2
    n_segments: 5
    kind: verification
    sweep_length_m: 0.025
    sweep_direction: [-0.554032293222323, 0.791240115236224, 0.258819045102521]
    speed_m_s: 0.02
  counts: {profiles: 500, rays: 64000, hits: 43750, in_range: 43750, dropped_incidence: 4675, spikes: 5,
    spikes_out_of_range: 0, points: 39075}
  start_ns: 1700000000915515360
  feature_ranges:
    x_s_m: [-0.006450668534796, 0.00585996478332386]
    dsz_m: [0.0777980961497145, 0.0818381336062824]
    alpha_rad: [-1.2245841744252, 1.22623377925185]
    beta_rad: [-0.894199544656284, 1.06631237323976]
  bag: pin_gauge_pos2
  storage: mcap
  bag_bytes: 1031510
- scenario: step_gauge_pos2
  description: step gauge h=10.0 mm, turntable position 2
  seed: 2023006
  hand_eye:
    frame: tool_T_lds (P_tool = t + Rx(a) Ry(b) Rz(c) P_lds)
    translation_m: [0.002345, -0.001234, -0.13]
    euler_xyz_rad: [0.012, -0.021, 0.035]
    quaternion_xyzw: [0.00581498064692987, -0.0106029985776163, 0.0174348383715027, 0.999774869074132]
    matrix_m:
    - [0.999167205664245, -0.034985138963452, -0.0209984565340338, 0.002345]
    - [0.0347385140373389, 0.999324424822071, -0.0119970661628139, -0.001234]
    - [0.0214039895248844, 0.0112576198969978, 0.999707524842478, -0.13]
    - [0.0, 0.0, 0.0, 1.0]
  error_field:
    kind: default
    seed: 0
    scale: 1.0
    off_ray_scale: 0.0
    coefficients_um: [12.0, -160.0, 5.0, -40.0, 8.0, 14.0, 13.0, 14.0, 12.0, 11.0, 7.0, 8.0, 7.0]
    units: inputs x_s, dsz mm, alpha, beta rad; output mm; coefficients um
  sensor:
    emitter_z_m: 0.08
    n_pixels: 128
    half_width_ref_m: 0.0075
    z_range_m: [-0.008, 0.008]
    noise_z_m: 1.5e-06
    noise_x_m: 5.0e-07
    dropout_base: 0.0005
    dropout_start_rad: 0.785398163397448
    dropout_full_rad: 1.30899693899575
    spike_fraction: 0.0001
    spike_range_m: [5.0e-05, 0.0005]
    profile_rate_hz: 200.0
    encoder_rate_hz: 500.0
    encoder_jitter_s: 0.0
    encoder_noise_m: 0.0
    stamp_latency_s: 0.0
    record_transitions: false
    epoch_ns: 1700000000000000000
    frame_id: lds
    seed: 2023006
  artifacts:
  - kind: step
    name: step_gauge_pos2
    origin_m: [0.0751373668198836, 0.0619677696393864, -0.00679919779768082]
    rotation:
    - [0.819152044288992, -0.554032293222323, 0.148452505549685]
    - [0.573576436351046, 0.791240115236224, -0.212012149896655]
    - [0.0, 0.258819045102521, 0.965925826289068]
    rotation_euler_xyz_rad: [0.216064874263315, 0.149003254771874, 0.59467552450736]
    step_height_m: 0.01
    low_height_m: 0.01
    block_width_m: 0.009
    block_length_m: 0.035
    base_size_m: [0.06, 0.06, 0.008]
    plane_normal: [0.148452505549685, -0.212012149896655, 0.965925826289068]
    upper_plane_offset_m: 0.0114488895484428
    lower_plane_offset_m: 0.00144888954844284
    nominal: {height_m: 0.01}
  path:
    name: step_gauge_pos2
    duration_s: 1.7
    n_sweeps: 1
    n_segments: 3
    kind: verification
    sweep_length_m: 0.03
    sweep_direction: [-0.554032293222323, 0.791240115236224, 0.258819045102521]
    speed_m_s: 0.02
  counts: {profiles: 300, rays: 38400, hits: 38400, in_range: 38373, dropped_incidence: 931, spikes: 2,
    spikes_out_of_range: 0, points: 37442}
  start_ns: 1700000000051280413
  feature_ranges:
    x_s_m: [-0.00787190552673154, 0.0071361305827398]
    dsz_m: [0.0749327672889587, 0.0852117018565595]
    alpha_rad: [0.0724719152630019, 0.259425477580181]
    beta_rad: [0.210486848914291, 0.210486848914291]
  bag: step_gauge_pos2
  storage: mcap
  bag_bytes: 624337
- scenario: plate_flat
  description: flat plate 30 x 24 mm tilted 0.0 rad about sensor X, 0.0 rad about sensor Y
  seed: 2023007
  hand_eye:
    frame: tool_T_lds (P_tool = t + Rx(a) Ry(b) Rz(c) P_lds)
    translation_m: [0.002345, -0.001234, -0.13]
    euler_xyz_rad: [0.012, -0.021, 0.035]
    quaternion_xyzw: [0.00581498064692987, -0.0106029985776163, 0.0174348383715027, 0.999774869074132]
    matrix_m:
    - [0.999167205664245, -0.034985138963452, -0.0209984565340338, 0.002345]
    - [0.0347385140373389, 0.999324424822071, -0.0119970661628139, -0.001234]
    - [0.0214039895248844, 0.0112576198969978, 0.999707524842478, -0.13]
    - [0.0, 0.0, 0.0, 1.0]
  error_field:
    kind: default
    seed: 0
    scale: 1.0
    off_ray_scale: 0.0
    coefficients_um: [12.0, -160.0, 5.0, -40.0, 8.0, 14.0, 13.0, 14.0, 12.0, 11.0, 7.0, 8.0, 7.0]
    units: inputs x_s, dsz mm, alpha, beta rad; output mm; coefficients um
  sensor:
    emitter_z_m: 0.08
    n_pixels: 128
    half_width_ref_m: 0.0075
    z_range_m: [-0.008, 0.008]
    noise_z_m: 1.5e-06
    noise_x_m: 5.0e-07
    dropout_base: 0.0005
    dropout_start_rad: 0.785398163397448
    dropout_full_rad: 1.30899693899575
    spike_fraction: 0.0001
    spike_range_m: [5.0e-05, 0.0005]
    profile_rate_hz: 200.0
    encoder_rate_hz: 500.0
    encoder_jitter_s: 0.0
    encoder_noise_m: 0.0
    stamp_latency_s: 0.0
    record_transitions: false
    epoch_ns: 1700000000000000000
    frame_id: lds
    seed: 2023007
  artifacts:
  - kind: plate
    name: plate_flat
    center_m: [0.1, 0.0, 0.0]
    rotation:
    - [0.999167205664245, -0.034985138963452, -0.0209984565340338]
    - [0.0347385140373389, 0.999324424822071, -0.0119970661628139]
    - [0.0214039895248844, 0.0112576198969978, 0.999707524842478]
    half_size_m: [0.015, 0.012]
    plane_normal: [-0.0209984565340338, -0.0119970661628139, 0.999707524842478]
    plane_offset_m: -0.00209984565340338
  path:
    name: plate_flat
    duration_s: 1.2
    n_sweeps: 1
    n_segments: 3
    kind: verification
    sweep_length_m: 0.02
    sweep_direction: [-0.034985138963452, 0.999324424822071, 0.0112576198969978]
    speed_m_s: 0.02
  counts: {profiles: 200, rays: 25600, hits: 25600, in_range: 25600, dropped_incidence: 13, spikes: 1,
    spikes_out_of_range: 0, points: 25587}
  start_ns: 1700000000202930653
  feature_ranges:
    x_s_m: [-0.00749958401681043, 0.00749958401681043]
    dsz_m: [0.0799955628459778, 0.0799955628459779]
    alpha_rad: [-0.0934767811585895, 0.0934767811585895]
    beta_rad: [-8.28933776810225e-19, -8.28933776810225e-19]
  bag: plate_flat
  storage: mcap
  bag_bytes: 422363
- scenario: plate_tilt_y
  description: flat plate 30 x 24 mm tilted 0.0 rad about sensor X, 0.6 rad about sensor Y
  seed: 2023008
  hand_eye:
    frame: tool_T_lds (P_tool = t + Rx(a) Ry(b) Rz(c) P_lds)
    translation_m: [0.002345, -0.001234, -0.13]
    euler_xyz_rad: [0.012, -0.021, 0.035]
    quaternion_xyzw: [0.00581498064692987, -0.0106029985776163, 0.0174348383715027, 0.999774869074132]
    matrix_m:
    - [0.999167205664245, -0.034985138963452, -0.0209984565340338, 0.002345]
    - [0.0347385140373389, 0.999324424822071, -0.0119970661628139, -0.001234]
    - [0.0214039895248844, 0.0112576198969978, 0.999707524842478, -0.13]
    - [0.0, 0.0, 0.0, 1.0]
  error_field:
    kind: default
    seed: 0
    scale: 1.0
    off_ray_scale: 0.0
    coefficients_um: [12.0, -160.0, 5.0, -40.0, 8.0, 14.0, 13.0, 14.0, 12.0, 11.0, 7.0, 8.0, 7.0]
    units: inputs x_s, dsz mm, alpha, beta rad; output mm; coefficients um
  sensor:
    emitter_z_m: 0.08
    n_pixels: 128
    half_width_ref_m: 0.0075
    z_range_m: [-0.008, 0.008]
    noise_z_m: 1.5e-06
    noise_x_m: 5.0e-07
    dropout_base: 0.0005
    dropout_start_rad: 0.785398163397448
    dropout_full_rad: 1.30899693899575
    spike_fraction: 0.0001
    spike_range_m: [5.0e-05, 0.0005]
    profile_rate_hz: 200.0
    encoder_rate_hz: 500.0
    encoder_jitter_s: 0.0
    encoder_noise_m: 0.0
    stamp_latency_s: 0.0
    record_transitions: false
    epoch_ns: 1700000000000000000
    frame_id: lds
    seed: 2023008
  artifacts:
  - kind: plate
    name: plate_tilt_y
    center_m: [0.1, 0.0, 0.0]
    rotation:
    - [0.83650490051934, -0.034985138963452, 0.546841468305794]
    - [0.0354449859557107, 0.999324424822071, 0.00971323450951313]
    - [-0.546811854642645, 0.0112576198969978, 0.837179826331551]
    half_size_m: [0.015, 0.012]
    plane_normal: [0.546841468305794, 0.00971323450951313, 0.837179826331551]
    plane_offset_m: 0.0546841468305794
  path:
    name: plate_tilt_y
    duration_s: 1.2
    n_sweeps: 1
    n_segments: 3
    kind: verification
    sweep_length_m: 0.02
    sweep_direction: [-0.034985138963452, 0.999324424822071, 0.0112576198969978]
    speed_m_s: 0.02
  counts: {profiles: 200, rays: 25600, hits: 25600, in_range: 25600, dropped_incidence: 16, spikes: 4,
    spikes_out_of_range: 0, points: 25584}
  start_ns: 1700000000608205187
  feature_ranges:
    x_s_m: [-0.00706785492671833, 0.00803662332110579]
    dsz_m: [0.0753904525516621, 0.0857239820917951]
    alpha_rad: [0.506523218841411, 0.69347678115859]
    beta_rad: [8.57357983446949e-18, 8.57357983446949e-18]
  bag: plate_tilt_y
  storage: mcap
  bag_bytes: 422371
- scenario: plate_tilt_x
  description: flat plate 30 x 24 mm tilted 0.6 rad about sensor X, 0.0 rad about sensor Y
  seed: 2023009
  hand_eye:
    frame: tool_T_lds (P_tool = t + Rx(a) Ry(b) Rz(c) P_lds)
    translation_m: [0.002345, -0.001234, -0.13]
    euler_xyz_rad: [0.012, -0.021, 0.035]
    quaternion_xyzw: [0.00581498064692987, -0.0106029985776163, 0.0174348383715027, 0.999774869074132]
    matrix_m:
    - [0.999167205664245, -0.034985138963452, -0.0209984565340338, 0.002345]
    - [0.0347385140373389, 0.999324424822071, -0.0119970661628139, -0.001234]
    - [0.0214039895248844, 0.0112576198969978, 0.999707524842478, -0.13]
    - [0.0, 0.0, 0.0, 1.0]
  error_field:
    kind: default
    seed: 0
    scale: 1.0
    off_ray_scale: 0.0
    coefficients_um: [12.0, -160.0, 5.0, -40.0, 8.0, 14.0, 13.0, 14.0, 12.0, 11.0, 7.0, 8.0, 7.0]
    units: inputs x_s, dsz mm, alpha, beta rad; output mm; coefficients um
  sensor:
    emitter_z_m: 0.08
    n_pixels: 128
    half_width_ref_m: 0.0075
    z_range_m: [-0.008, 0.008]
    noise_z_m: 1.5e-06
    noise_x_m: 5.0e-07
    dropout_base: 0.0005
    dropout_start_rad: 0.785398163397448
    dropout_full_rad: 1.30899693899575
    spike_fraction: 0.0001
    spike_range_m: [5.0e-05, 0.0005]
    profile_rate_hz: 200.0
    encoder_rate_hz: 500.0
    encoder_jitter_s: 0.0
    encoder_noise_m: 0.0
    stamp_latency_s: 0.0
    record_transitions: false
    epoch_ns: 1700000000000000000
    frame_id: lds
    seed: 2023009
  artifacts:
  - kind: plate
    name: plate_tilt_x
    center_m: [0.1, 0.0, 0.0]
    rotation:
    - [0.999167205664245, -0.0407311016139562, 0.00242332136072161]
    - [0.0347385140373389, 0.818003985543129, -0.574162620934203]
    - [0.0214039895248844, 0.573768644138793, 0.818737694402517]
    half_size_m: [0.015, 0.012]
    plane_normal: [0.00242332136072161, -0.574162620934203, 0.818737694402517]
    plane_offset_m: 0.000242332136072161
  path:
    name: plate_tilt_x
    duration_s: 1.2
    n_sweeps: 1
    n_segments: 3
    kind: verification
    sweep_length_m: 0.02
    sweep_direction: [-0.0407311016139562, 0.818003985543129, 0.573768644138794]
    speed_m_s: 0.02
  counts: {profiles: 200, rays: 25600, hits: 25600, in_range: 25600, dropped_incidence: 7, spikes: 2,
    spikes_out_of_range: 0, points: 25593}
  start_ns: 1700000000163861850
  feature_ranges:
    x_s_m: [-0.00751535626424942, 0.00751535626424942]
    dsz_m: [0.0801638001519937, 0.0801638001519938]
    alpha_rad: [-0.0934767811585895, 0.0934767811585895]
    beta_rad: [0.6, 0.6]
  bag: plate_tilt_x
  storage: mcap
  bag_bytes: 422371
