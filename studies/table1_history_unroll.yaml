# The paper's Table I: history length H and multi-step loss horizon U, for the four encoders, decoupled
# predictor, 60-step forecasts on the unseen (test) flights, under both evaluation protocols.
#
#   lhdyn sweep studies/table1_history_unroll.yaml --dataset DATA --out sweeps/table1            # cpu budget
#   lhdyn sweep studies/table1_history_unroll.yaml --dataset DATA --out sweeps/table1 --budget paper \
#       --gpus-per-trial 1 --address HEAD:6379
#
# Rows as in the paper: H 1 with U 1 for the MLP only (the sequence encoders need a sequence), then every
# (H, U) in {5, 10, 20} x {1, 5, 10} for all four encoders: 37 configurations, x 2 parametrisations.
name: table1_history_unroll
table: history_unroll
description: "Impact of the history length H and the multi-step loss horizon U (paper Table I)"
fixed:
  # the paper's model under every option a parametrisation below does not name (lhdyn train's default
  # recipe is the bundled one)
  parametrisation: paper
  predictor: decoupled
grid:
  encoder: [mlp, lstm, gru, tcn]
cases:
  - {history: 1, unroll: 1}
  - {history: 5, unroll: 1}
  - {history: 5, unroll: 5}
  - {history: 5, unroll: 10}
  - {history: 10, unroll: 1}
  - {history: 10, unroll: 5}
  - {history: 10, unroll: 10}
  - {history: 20, unroll: 1}
  - {history: 20, unroll: 5}
  - {history: 20, unroll: 10}
exclude:
  - {history: 1, encoder: [lstm, gru, tcn]}
# Every study runs twice: the paper's model (no kinematic options), and the bundled model's options
# (known kinematics in the structure, see docs/training.md).
parametrisations:
  paper: {}
  bundled: {attitude_frame: body, velocity_frame: body, detach_attitude: true, out_lr_scale: 0.03}
evaluation:
  split: test
  horizon: 60
  protocols: [paper, coupled]
  stride: 1
  batch: 1024
budgets:
  # cpu: 74 trials in about 40 minutes on 2 cores (1 CPU per trial, 2 at a time). What is cut against the
  # paper: the compact preset (TCN 64/64/64, LSTM/GRU 2 x 64, MLP 256/128/128, decoder 128/64) instead of
  # §V-B's sizes; 400 iterations at batch 256 instead of 50 k at batch 512 (one training step at batch 256,
  # H 20, U 10, one core: LSTM 0.68 s, GRU 0.73 s, TCN 0.14 s, MLP 0.11 s; the sequence encoders at long
  # H x U set the budget); 1 seed instead of 3 (no spread); validation on 1024 windows; the test windows
  # every 40 steps (~600 windows on 4 test flights of 60 s) instead of every step.
  cpu:
    preset: compact
    iterations: 400
    batch: 256
    eval_every: 100
    valid_windows: 1024
    seeds: [0]
    evaluation: {stride: 40}
  # paper: §V-B sizes, 50 k iterations at batch 512 (warm-up 5 k = the 10 % default), 3 seeds, every window.
  paper:
    preset: paper
    iterations: 50000
    batch: 512
    eval_every: 1000
    device: cuda
    seeds: [0, 1, 2]
