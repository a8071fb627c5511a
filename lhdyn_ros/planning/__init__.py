"""The planner room: model-predictive control on the forecasts, and closed-loop flights in RotorPy.

- :mod:`.dynamics`: the contract a planner scores candidates through (``rollout``), and the learned,
  fitted-physics and nominal models behind it;
- :mod:`.reference`: reference trajectories (CSV files, the simulator's families, poses);
- :mod:`.mpc`: the cost, ``evaluate_action_sequences`` and the :class:`~.mpc.Planner`;
- :mod:`.plant`: the simulated vehicle (RotorPy with drag, motor lag, wind, noisy measurements);
- :mod:`.fly`: ``lhdyn fly``, one lockstep closed-loop flight.
"""
