# tests/specs/quadrotor_limited.yaml with algorithm newton (issue 11 done-when): 50 ms horizon,
# weight terminal (a hard one is infeasible: 0.8 rad in 50 ms needs 16 rad/s, the box allows 2)
name: quadrotor_newton_limited
description: Quaternion attitude kinematics with body rates limited to 2 rad/s
states: [q0, q1, q2, q3]
inputs: [p, q, r]
parameters: {}
dynamics:
  F: [0, 0, 0, 0]
  G:
    - [-q1/2, -q2/2, -q3/2]
    - [ q0/2, -q3/2,  q2/2]
    - [ q3/2,  q0/2, -q1/2]
    - [-q2/2,  q1/2,  q0/2]
cost:
  Q: [1, 1, 1, 1]          # the paper gives no Q; identity as in interface.md
  R: [10, 15, 20]
  Q_f: [10000, 10000, 10000, 10000]   # weight terminal: settles with tau ~ 53 ms (Q_f = 1: barely moves)
expansion:
  order: 3
  point: [1, 0, 0, 0]
series:
  order: 8
controller:
  sample_time: 0.001
  step_size: 100          # Algorithm 1 (offline_init) only: below 1/(Ts lambda_max(M Q_f M)) = 160
  tolerance: 1.0e-3
  max_iterations: 100000
  algorithm: newton
  horizon: 0.05
  terminal: weight
validation:
  radius: 0.2
  samples: 6
  seed: 0
  duration: 1.0
  # rotation about the body x axis by 0.3*sin(2 t): a unit quaternion at every t
  reference:
    - cos(0.15*sin(2*t))
    - sin(0.15*sin(2*t))
    - 0
    - 0
constraints:
  u_min: [-2, -2, -2]
  u_max: [2, 2, 2]
