rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 15001021637
  files:
  - duration:
      nanoseconds: 15001021637
    message_count: 6002
    path: flight_001_parabola.db3
    starting_time:
      nanoseconds_since_epoch: 1700001000000537602
  message_count: 6002
  relative_file_paths:
  - flight_001_parabola.db3
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700001000000537602
  storage_identifier: sqlite3
  topics_with_message_count:
  - message_count: 3001
    topic_metadata:
      name: /odom
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  - message_count: 3001
    topic_metadata:
      name: /motor_speeds
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float32MultiArray
      type_description_hash: 
        RIHS01_0599f6f85b4bfca379873a0b4375a0aca022156bd2d7021275d116ed1fa8bfe0
  version: 9
