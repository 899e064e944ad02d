# The quaternion kinematics with a full input weight R and Algorithm 2 (series input):
# exercises the exact box projection (ir.ProjectBox) in the step and in input_at.
name: quadrotor_full_r
description: Quaternion attitude kinematics, full R, series input, mixed bounds
states: [q0, q1, q2, q3]
inputs: [p, q, r]
parameters: {w: 1.5}
dynamics:
  F: [0, 0, 0, 0]
  G:
    - [-q1/2, -q2/2, -q3/2]
    - [ q0/2, -q3/2,  q2/2]
    - [ q3/2,  q0/2, -q1/2]
    - [-q2/2,  q1/2,  q0/2]
cost:
  Q: [1, 1, 1, 1]
  R: [[10, 4, 1], [4, 15, 3], [1, 3, 20]]
expansion: {order: 3, point: [1, 0, 0, 0]}
series: {order: 8}
controller: {sample_time: 0.001, step_size: 200, algorithm: series}
constraints:
  u_min: [-w, -2*w, null]     # r unbounded below
  u_max: [w, inf, 1]
