rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 21010000000
  files:
  - duration:
      nanoseconds: 21010000000
    message_count: 13482
    path: calibration.db3
    starting_time:
      nanoseconds_since_epoch: 1700000000199645801
  message_count: 13482
  relative_file_paths:
  - calibration.db3
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000199645801
  storage_identifier: sqlite3
  topics_with_message_count:
  - message_count: 2976
    topic_metadata:
      name: /lds/profile
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/PointCloud2
      type_description_hash: 
        RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5
  - message_count: 10506
    topic_metadata:
      name: /axes/joint_states
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  version: 9
