# algorithm newton on the paper's quaternion kinematics (bench/step.py: the C step cost with
# a 20 ms horizon, issue 10); the rest is specs/quadrotor_attitude.yaml.
# The paper's section IV example: quaternion attitude kinematics driven by body rates.
# G follows the kinematics dq/dt = 1/2 q (x) [0, p, q, r]; the paper's printed G has a
# sign slip in its last entry (G[3][2] must be +q0/2, which keeps |q| constant).
name: quadrotor_newton
description: Quaternion attitude kinematics (paper, section IV)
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
  Q_f: [1, 1, 1, 1]
expansion:
  order: 3
  point: [1, 0, 0, 0]
series:
  order: 8
controller:
  sample_time: 0.001
  step_size: 200
  tolerance: 1.0e-3
  max_iterations: 100000
  algorithm: newton
  horizon: 0.02
  terminal: hard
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
