name: pendulum_newton
description: Damped pendulum held at 0.3 rad by algorithm newton
states: [theta, omega]
inputs: [tau]
parameters: {m: 1.0, l: 0.5, g: 9.81, b: 0.1}
dynamics:
  f:
    - omega
    - -g/l*sin(theta) - b/(m*l**2)*omega + tau/(m*l**2)
cost:
  Q: [1, 0.1]
  R: [1]
  u_ref: [m*g*l*sin(0.3)]
expansion: {order: 5, point: [0, 0]}
series: {order: 8}
controller:
  sample_time: 0.01
  step_size: 0.05
  algorithm: newton
  horizon: 0.5
  terminal: hard
