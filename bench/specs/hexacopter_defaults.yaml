# AutoGenU's hexacopter climb (issue 18) written as a user would: its model, weights,
# u_ref = m g / 6, Q_f = Q, horizon 1 s, Ts 10 ms; the orders as `gdnmpc-gen init` writes
# them (expansion 3, series 6); every other controller knob (intervals, shooting, nodes,
# jacobian_order, series_form, terminal = weight, newton_iterations, tolerances) at its
# default. Used by bench/compare_peers.py; the hand-tuned spec is
# tests/specs/hexacopter_newton.yaml.
name: hexacopter_defaults
states: [X, Y, Z, phi, theta, psi, dX, dY, dZ, dphi, dtheta, dpsi]
inputs: [u1, u2, u3, u4, u5, u6]
parameters:
  m: 1.44
  l: 0.23
  k: 1.6e-09
  Ixx: 0.0348
  Iyy: 0.0459
  Izz: 0.0977
  gamma: 0.01
  g: 9.80665
dynamics:
  f:
    - dX
    - dY
    - dZ
    - dphi
    - dtheta
    - dpsi
    - (cos(psi)*sin(theta)*cos(phi) + sin(psi)*sin(phi))*(u1 + u2 + u3 + u4 + u5 + u6)/m
    - (sin(psi)*sin(theta)*cos(phi) - cos(psi)*sin(phi))*(u1 + u2 + u3 + u4 + u5 + u6)/m
    - -g + cos(phi)*cos(theta)*(u1 + u2 + u3 + u4 + u5 + u6)/m
    - (Iyy - Izz)/Ixx*dtheta*dpsi + l*(-u1/2 - u2 - u3/2 + u4/2 + u5 + u6/2)/Ixx
    - (Izz - Ixx)/Iyy*dphi*dpsi + l*(-sqrt(3)/2*u1 + sqrt(3)/2*u3 + sqrt(3)/2*u4 - sqrt(3)/2*u6)/Iyy
    - (Ixx - Iyy)/Izz*dphi*dtheta + (k*(-u1 + u2 - u3 + u4 - u5 + u6) - gamma*dpsi)/Izz
cost:
  Q: [1, 1, 1, 0.01, 0.01, 0, 0.01, 0.01, 0.01, 0.1, 0.1, 0.001]
  R: [0.01, 0.01, 0.01, 0.01, 0.01, 0.01]
  Q_f: [1, 1, 1, 0.01, 0.01, 0, 0.01, 0.01, 0.01, 0.1, 0.1, 0.001]   # Q_f = Q (AutoGenU's)
  u_ref: [m*g/6, m*g/6, m*g/6, m*g/6, m*g/6, m*g/6]   # hover thrust
expansion:
  order: 3
  point: [0, 0, 5, 0, 0, 0, 0, 0, 0, 0, 0, 0]
series:
  order: 6
controller:
  sample_time: 0.01
  step_size: 5.0e-07
  algorithm: newton
  horizon: 1.0
validation:
  initial_state: [0, 0, 4.5, 0, 0, 0, 0, 0, 0, 0, 0, 0]   # climb 0.5 m to hover at 5 m
  duration: 5.0
