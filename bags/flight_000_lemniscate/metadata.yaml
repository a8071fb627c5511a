rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 15000769255
  files:
  - duration:
      nanoseconds: 15000769255
    message_count: 6002
    path: flight_000_lemniscate.mcap
    starting_time:
      nanoseconds_since_epoch: 1700000000000507243
  message_count: 6002
  relative_file_paths:
  - flight_000_lemniscate.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000000507243
  storage_identifier: mcap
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
