# specs/pendulum_newton.yaml with its mass m, length l, input weight r and terminal weight
# q as runtime parameters (docs/newton.md, "Runtime parameters"): u_ref, the holding torque
# m g l sin(0.3), follows set_parameters. q enters only with `terminal: weight`
# (tests/test_parameters.py switches the terminal); with `hard` it is unused.
name: pendulum_newton_runtime
description: Damped pendulum held at 0.3 rad by algorithm newton, runtime mass, length and weights
states: [theta, omega]
inputs: [tau]
parameters:
  m: {value: 1.0, runtime: true}   # kg
  l: {value: 0.5, runtime: true}   # m
  r: {value: 1.0, runtime: true}   # input weight
  q: {value: 1.0, runtime: true}   # terminal weight (terminal: weight only)
  g: 9.81                          # m/s^2
  b: 0.1                           # N m s/rad
dynamics:
  f:
    - omega
    - -g/l*sin(theta) - b/(m*l**2)*omega + tau/(m*l**2)
cost:
  Q: [1, 0.1]
  R: [r]
  Q_f: [q, 0.1*q]
  u_ref: [m*g*l*sin(0.3)]   # the holding torque at theta = 0.3
expansion:
  order: 5
  point: [0, 0]
series:
  order: 8
controller:
  sample_time: 0.01
  step_size: 0.05
  algorithm: newton
  horizon: 0.5
  terminal: hard
  intervals: 12             # fixed: the automatic count is chosen at the spec's values (docs/newton.md)
validation:
  radius: [0.2, 0.2]
  samples: 4
  duration: 1.0
  reference:
    - 0.2*sin(t)
    - 0.2*cos(t)
