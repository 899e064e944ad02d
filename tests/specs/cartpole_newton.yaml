# algorithm newton on AutoGenU's cart-pole (issue 10: held upright from 0.25 rad off,
# horizon 0.5 s, Ts 10 ms, Q = Q_f); the rest of this header is tests/specs/cartpole_simplified.yaml's.
# AutoGenU's cart-pole (autogenu-jupyter examples, cartpole.ipynb): cart position y, pole
# angle theta (theta = pi upright), their rates; one force on the cart. Algorithm 3
# (`simplified`) cannot hold it upright: M = G R^-1 G^T is zero on the y and theta rows,
# so it never sees the angle error. `validate` must say so (tests/test_validate.py).
name: cartpole_newton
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
  order: 12               # M: the series over each 14 ms sub-interval (docs/newton.md)
controller:
  sample_time: 0.01
  step_size: 100
  algorithm: newton
  horizon: 0.5
  terminal: hard
  intervals: 36          # the linearised estimate says 4 at M = 12: too few where lam0 is large (docs/newton.md)
validation:
  radius: [0.01, 0.01, 0.01, 0.01]
  duration: 1.0
  budget: 400         # s for the whole validate run (measured 52 s here, 2026-12-18: the
                      # closed loop and agreement's cold start run the generated C)
