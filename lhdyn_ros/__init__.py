"""lhdyn_ros: learn a quadrotor's long-horizon dynamics from flight logs and serve forecasts over ROS 2.

Rooms, in the order data flows: ``data`` (bags -> datasets, windows) -> ``model`` (encoders, predictors)
-> ``rollout`` (one multi-step unroll) -> ``train`` -> ``evaluate`` / ``metrics`` / ``baselines`` ->
``engine`` (fast forecasts) -> ``node`` (ROS 2 predictor_node).
"""

__version__ = "0.1.0"
