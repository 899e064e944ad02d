# algorithm newton on the paper's quaternion kinematics (bench/step.py: the C step cost with
# a 20 ms horizon, issue 10), on the problem of the paper study's ours-newton row and of
# acados RTI (Q x 1e4): Q x 1e4, terminal weight N Ts Q_f x 1e4 = 200, one sub-interval,
# series order 8, Jacobian at order 1 (examples/quadrotor_study.write_newton_spec writes the same problem;
# bench/compare_nmpc.py times it against acados and IPOPT on the study's closed loop).
# The rest is specs/quadrotor_attitude.yaml.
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
  Q: [10000, 10000, 10000, 10000]
  R: [10, 15, 20]
  Q_f: [200, 200, 200, 200]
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
  terminal: weight
  intervals: 1
  jacobian_order: 1
  series_form: unrolled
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
