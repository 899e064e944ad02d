# A double integrator whose force limit is a runtime parameter (tests/test_limits.py):
# the box follows set_parameters, which refuses an empty one.
name: box_runtime
states: [x, v]
inputs: [f]
parameters:
  m: {value: 2.0, runtime: true}
  fmax: {value: 1.0, runtime: true}
dynamics:
  F: [v, -0.5*v]
  G: [[0], [1/m]]
cost: {Q: [1, 1], R: [[0.5]]}
expansion: {order: 1}
series: {order: 4}
controller: {sample_time: 0.01, step_size: 5}
constraints:
  u_min: [-fmax]
  u_max: [fmax/2]
