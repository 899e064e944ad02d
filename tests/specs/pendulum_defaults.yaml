# The shipped damped pendulum with every validation setting at its default (issue 8: it
# must pass on the default reference, the equilibrium at x-bar).
# A damped pendulum driven by a torque at the pivot:
#   m l^2 theta'' = -m g l sin(theta) - b theta' + tau
name: pendulum_defaults
description: Damped pendulum with a pivot torque (angle in rad, torque in N m)
states: [theta, omega]
inputs: [tau]
parameters:
  m: 1.0          # kg
  l: 0.5          # m
  g: 9.81         # m/s^2
  b: 0.1          # N m s/rad
dynamics:
  f:
    - omega
    - -g/l*sin(theta) - b/(m*l**2)*omega + tau/(m*l**2)
cost:
  Q: [1, 0.1]
  R: [1]
expansion:
  order: 5
  point: [0, 0]
series:
  order: 6
controller:
  sample_time: 0.01
  step_size: 0.05
  algorithm: series     # Algorithm 2: u(t) follows the power series over each Ts
