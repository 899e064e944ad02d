# algorithm newton (docs/newton.md) on the damped pendulum of damped_pendulum.yaml: hold
# theta = 0.3 rad against gravity, a set-point Algorithm 3 cannot reach (its M = G R^-1 G^T
# is zero on the theta row). u_ref is the torque that holds the pendulum there; the tracking
# TPBVP over T = 0.5 s is solved per sample by one warm-started Newton step.
name: pendulum_newton
description: Damped pendulum held at 0.3 rad by algorithm newton (tracking TPBVP over 0.5 s)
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
  u_ref: [m*g*l*sin(0.3)]   # the holding torque at theta = 0.3
expansion:
  order: 5
  point: [0, 0]
series:
  order: 8
controller:
  sample_time: 0.01
  step_size: 0.05           # Algorithm 1 (offline_init) only
  algorithm: newton
  horizon: 0.5
  terminal: hard            # x(T) = x_ref; the weight Q_f = I is too weak here (docs/newton.md)
validation:
  radius: [0.2, 0.2]
  samples: 4
  duration: 1.0
  reference:            # a consistent swing: omega = d(theta)/dt
    - 0.2*sin(t)
    - 0.2*cos(t)
