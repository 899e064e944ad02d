# acados' getting-started pendulum on a cart (examples/acados_python/getting_started,
# pendulum_model.py): cart position p, pole angle theta (theta = 0 upright, pi hanging),
# their rates; one force F on the cart. M = 1 kg cart, m = 0.1 kg pole mass, l = 0.8 m,
# g = 9.81. The accelerations divide by the mass matrix's determinant
# M + m - m cos(theta)^2, which no Taylor cubic follows through a swing: the spec is
# compiled with the exact model (issue 19; Q = 2 diag(1e3, 1e3, 1e-2, 1e-2), R = 2e-2,
# T = 1 s, Ts = 50 ms as acados' closed-loop example).
name: pendulum_cart_acados
states: [p, theta, v, omega]
inputs: [F]
parameters:
  M: 1.0
  m: 0.1
  l: 0.8
  g: 9.81
definitions:
  den: M + m - m*cos(theta)**2
dynamics:
  f:
    - v
    - omega
    - (-m*l*sin(theta)*omega**2 + m*g*cos(theta)*sin(theta) + F) / den
    - (-m*l*cos(theta)*sin(theta)*omega**2 + F*cos(theta) + (M + m)*g*sin(theta)) / (l*den)
cost:
  Q: [2000, 2000, 0.02, 0.02]
  R: [0.04]
expansion: exact
series:
  order: 24              # Q = 2000 makes the costate the fast series: at M = 10 the 50 ms
                         # sub-interval's series is off cvodes by 2e-7, at 18 by 3e-12
                         # near x-bar; along the TPBVP solution (|lam| ~ 100) M = 18 leaves lam0
                         # 1e-6 off CasADi's multiple shooting, M = 26 1.6e-9. validate's
                         # newton_tpbvp still reports a miss: it re-integrates the horizon in one
                         # cvodes run (rho T = 19: a 1e-12 error grows by exp(19) = 2e8)
controller:
  sample_time: 0.05
  step_size: 1
  algorithm: newton
  horizon: 1.0
  terminal: weight
  intervals: 20           # h = Ts = 50 ms (the plan would take 11 at M = 18: 91 ms, 3e-7 off cvodes)
validation:
  radius: [0.1, 0.3, 0.1, 0.3]
  duration: 1.0
