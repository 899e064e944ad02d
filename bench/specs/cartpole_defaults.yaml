# AutoGenU's cart-pole held upright from 0.25 rad off (issue 18) written as a user would:
# its model and weights, horizon 0.5 s, Ts 10 ms, the hard terminal; the orders as
# `gdnmpc-gen init` writes them (expansion 3, series 6); every other controller knob
# (intervals, shooting, nodes, jacobian_order, series_form, newton_iterations, tolerances)
# at its default. Used by bench/compare_peers.py; the hand-tuned spec is
# tests/specs/cartpole_newton.yaml (intervals 36, series order 12).
name: cartpole_defaults
states: [y, theta, dy, dtheta]
inputs: [f]
parameters:
  m_c: 2.0
  m_p: 0.2
  l: 0.5
  g: 9.80665
dynamics:
  f:
    - dy
    - dtheta
    - (f + m_p*sin(theta)*(l*dtheta**2 + g*cos(theta))) / (m_c + m_p*sin(theta)**2)
    - (-f*cos(theta) - m_p*l*dtheta**2*cos(theta)*sin(theta) - (m_c + m_p)*g*sin(theta)) / (l*(m_c + m_p*sin(theta)**2))
cost:
  Q: [2.5, 10, 0.01, 0.01]
  R: [1]
  Q_f: [2.5, 10, 0.01, 0.01]
expansion:
  order: 3
  point: [0, pi, 0, 0]
series:
  order: 6
controller:
  sample_time: 0.01
  step_size: 100
  algorithm: newton
  horizon: 0.5
  terminal: hard
validation:
  initial_state: [0, 2.8915926535897931, 0, 0]   # pi - 0.25
  duration: 5.0
