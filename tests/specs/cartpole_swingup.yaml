# AutoGenU's cart-pole swing-up (mayataka/autogenu-jupyter at commit
# 7ee1710d4c8d2f4bceea70d5a2560d12eec29c8f, cartpole.ipynb): m_c = 2, m_p = 0.2, l = 0.5,
# g = 9.80665 (set_scalar_vars), its cost L = 1/2 sum q_i (x_i - x_ref_i)^2 + 1/2 r u^2 and
# phi = 1/2 sum q_terminal_i (x_i - x_ref_i)^2 with q = q_terminal = [2.5, 10, 0.01, 0.01],
# r = 1, x_ref = [0, pi, 0, 0], |u| <= 15 (u_min, u_max), T_f = 2 s, from hanging at rest
# (initial_state [0, 0, 0, 0]). Not AutoGenU's: the box is the minimiser's clip where
# AutoGenU writes u^2 + u_dummy^2 = 15^2 with a dummy input (weight r = 0.01, linear 0.1);
# the horizon grows as AutoGenU's (cold_start: grow, alpha = 1); Ts = 10
# ms (its simulation: 1 ms); the model's centripetal term is l dtheta^2, as
# tests/specs/cartpole_newton.yaml (the notebook at that commit writes l*x[1]*x[1], theta^2).
# The exact model (expansion: exact): the swing-up goes far from any expansion point.
name: cartpole_swingup
description: AutoGenU's cart-pole swung up from hanging, |f| <= 15 N, T 2 s, Ts 10 ms, exact model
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
expansion: exact
series:
  order: 12
controller:
  sample_time: 0.01
  step_size: 1
  algorithm: newton
  horizon: 2.0
  terminal: weight
  shooting: single
  cold_start: grow        # AutoGenU's T_f (1 - exp(-alpha t)), alpha = horizon_rate = 1 (its alpha)
  intervals: 50           # h = 40 ms (the plan's 14, 143 ms, lost the solve in the swing)
  newton_iterations: 3    # (1: 92 steps code 1 in the swing; docs/newton.md, "The cold start")
constraints:
  u_min: [-15]
  u_max: [15]
validation:
  radius: [0.1, 0.1, 0.1, 0.1]
  duration: 10.0
  reference: [0, pi, 0, 0]
  initial_state: [0, 0, 0, 0]
