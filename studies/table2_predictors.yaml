# The paper's Table II: the three predictor types (full-state, multi-head, decoupled) with a TCN encoder,
# H 20, U 10, per unseen flight ordered by mean speed, 60-step forecasts, both evaluation protocols.
#
#   lhdyn sweep studies/table2_predictors.yaml --dataset DATA --out sweeps/table2
name: table2_predictors
table: predictors
description: "Predictor types across flights of different aggressiveness (paper Table II)"
fixed:
  # the paper's model under every option a parametrisation below does not name (lhdyn train's default
  # recipe is the bundled one)
  parametrisation: paper
  encoder: tcn
  history: 20
  unroll: 10
grid:
  predictor: [full_state, multi_head, decoupled]
parametrisations:
  paper: {}
  bundled: {attitude_frame: body, velocity_frame: body, detach_attitude: true, out_lr_scale: 0.03}
# detach_attitude separates the two networks of a decoupled predictor; the one-network predictors run the
# other bundled options without it (attitude_frame has no effect on full_state, which adds Δq to q).
adjust:
  - when: {predictor: [full_state, multi_head]}
    set: {detach_attitude: false}
evaluation:
  split: test
  horizon: 60
  protocols: [paper, coupled]
  stride: 1
  batch: 1024
budgets:
  # cpu: 12 trials in about 12 minutes on 2 cores. Cut against the paper: the compact preset, 600
  # iterations at batch 512 instead of 50 k, 2 seeds instead of 10, validation on 1024 windows, the test
  # windows every 40 steps.
  cpu:
    preset: compact
    iterations: 600
    batch: 512
    eval_every: 150
    valid_windows: 1024
    seeds: [0, 1]
    evaluation: {stride: 40}
  # paper: §V-B sizes, 50 k iterations at batch 512, 10 seeds, every window.
  paper:
    preset: paper
    iterations: 50000
    batch: 512
    eval_every: 1000
    device: cuda
    seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
