# The paper's Table III: input subsets of the state, the control u always included; decoupled TCN, H 20,
# U 10, 60-step forecasts on the unseen flights, both evaluation protocols. The paper reports the velocity
# (δv), body-rate (δω) and attitude (δq) errors of the rows whose inputs contain that quantity.
#
#   lhdyn sweep studies/table3_inputs.yaml --dataset DATA --out sweeps/table3
name: table3_inputs
table: inputs
description: "Input state configurations (paper Table III)"
fixed:
  # the paper's model under every option a parametrisation below does not name (lhdyn train's default
  # recipe is the bundled one)
  parametrisation: paper
  encoder: tcn
  predictor: decoupled
  history: 20
  unroll: 10
grid:
  inputs: ["v,u", "v,w,u", "v,q,u", "w,u", "q,w,u", "q,u", "v,q,w,u"]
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
  # cpu: 14 trials in about 20 minutes on 2 cores. Cut against the paper: the compact preset, 600
  # iterations at batch 512 instead of 50 k, 1 seed instead of 3, validation on 1024 windows, the test
  # windows every 40 steps.
  cpu:
    preset: compact
    iterations: 600
    batch: 512
    eval_every: 150
    valid_windows: 1024
    seeds: [0]
    evaluation: {stride: 40}
  # paper: §V-B sizes, 50 k iterations at batch 512, 3 seeds, every window.
  paper:
    preset: paper
    iterations: 50000
    batch: 512
    eval_every: 1000
    device: cuda
    seeds: [0, 1, 2]
