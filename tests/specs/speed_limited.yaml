# A double integrator p'' = a steered from rest at 0 to p = 1 with its speed held at
# v <= 0.5 (docs/constraints.md): the unconstrained tracking optimum runs at up to 0.7.
name: speed_limited
description: double integrator to p = 1 with v <= 0.5 (a state constraint, algorithm newton)
states: [p, v]
inputs: [a]
parameters:
  vmax: 0.5
dynamics:
  F: [v, 0]
  G:
    - [0]
    - [1]
cost:
  Q: [10, 1]
  R: [1]
  Q_f: [1, 1]
expansion:
  order: 1
  point: [0, 0]
series:
  order: 8
controller:
  sample_time: 0.01
  step_size: 1
  algorithm: newton
  horizon: 1.0
  intervals: 20
constraints:
  x_max: [.inf, vmax]
  penalty: 50
  smoothing: 20
validation:
  reference: [1, 0]
  initial_state: [0, 0]
  duration: 4
