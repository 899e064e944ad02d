# The damped pendulum of damped_pendulum.yaml with its mass, length and input weight as
# runtime parameters: controller_set_parameters / Controller.set_parameters change them
# without recompiling (the coefficients that depend on them are recomputed there, never
# in a step).
#   m l^2 theta'' = -m g l sin(theta) - b theta' + tau
name: pendulum_runtime
description: Damped pendulum with runtime mass, length and input weight
states: [theta, omega]
inputs: [tau]
parameters:
  m: {value: 1.0, runtime: true}   # kg
  l: {value: 0.5, runtime: true}   # m
  r: {value: 1.0, runtime: true}   # input weight
  g: 9.81                          # m/s^2, compile-time constant
  b: 0.1                           # N m s/rad
dynamics:
  f:
    - omega
    - -g/l*sin(theta) - b/(m*l**2)*omega + tau/(m*l**2)
cost:
  Q: [1, 0.1]
  R: [r]
expansion:
  order: 5
  point: [0, 0]
series:
  order: 6
controller:
  sample_time: 0.01
  step_size: 0.05
  algorithm: simplified
validation:
  radius: [0.2, 0.2]
  samples: 4
  duration: 1.0
  reference:
    - 0.2*sin(t)
    - 0.2*cos(t)
