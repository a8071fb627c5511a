"""The ROS 2 side of lhdyn_ros: ``predictor_node`` and its helpers (sample ring, message conversion)."""
