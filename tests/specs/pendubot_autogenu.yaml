# AutoGenU's pendubot, from mayataka/autogenu-jupyter at commit
# 7ee1710d4c8d2f4bceea70d5a2560d12eec29c8f, pendubot.ipynb: the state equation f (cell
# "Define the state equation"; pow(a, 0.2e1) written a**2, 0.2e1 as 2, x[0..3] as
# th1, th2, dth1, dth2, u[0] as tau; checked equal term by term with SymPy), its parameters
# (set_scalar_vars; l2 is declared but unused), its cost L = 1/2 sum q_i (x_i - x_ref_i)^2
# + 1/2 r u^2 and phi = 1/2 sum q_terminal_i (x_i - x_ref_i)^2 (ours has the same 1/2),
# q = q_terminal = [1, 1, 0.1, 0.1], r = 0.1, x_ref = [pi, 0, 0, 0] (th1 = pi upright, th2
# the second link relative to the first), its saturation -5 <= u <= 5
# (add_control_input_saturation), T_f = 1 s and sampling_time = 1 ms. Not AutoGenU's: its
# horizon grows as T_f (1 - exp(-alpha t)) (ours is fixed at T_f), and its simulation swings
# up from hanging (initial_state [0, 0, 0, 0]); a Taylor model about upright cannot, so the
# validation scenario starts 0.2 rad off upright (th1 = pi - 0.2).
name: pendubot_autogenu
description: AutoGenU's pendubot held upright, its weights, |u| <= 5, T 1 s, Ts 1 ms
states: [th1, th2, dth1, dth2]
inputs: [tau]
parameters:
  m1: 0.2
  m2: 0.7
  l1: 0.3
  d1: 0.15
  d2: 0.257
  J1: 0.006
  J2: 0.051
  g: 9.80665
dynamics:
  f:
    - dth1
    - dth2
    - -(sin(th1 + th2) * d2 * g * m2 + g * (d1 * m1 + l1 * m2) * sin(th1) - 2 * d2 * (dth1 + dth2 / 2) * l1 * dth2 * m2 * sin(th2) - tau) / (2 * d2 * m2 * l1 * cos(th2) + d1 * d1 * m1 + d2 * d2 * m2 + l1 * l1 * m2 + J1 + J2)
    - (g * d2 * l1 * m2 * (d1 * m1 + l1 * m2) * sin(th1 - th2) / 2 - d2 * d2 * g * l1 * m2 * m2 * sin(th1 + 2 * th2) / 2 - (d1 * d1 * m1 - d1 * l1 * m1 / 2 + l1 * l1 * m2 / 2 + J1) * m2 * g * d2 * sin(th1 + th2) - l1 * l1 * m2 * m2 * d2 * d2 * (dth1**2 + dth1 * dth2 + dth2**2 / 2) * sin(2 * th2) - l1 * m2 * d2 * (((dth1 + dth2)**2 * d2 * d2 + dth1**2 * l1 * l1) * m2 + (d1 * d1 * m1 + J1 + J2) * dth1**2 + 2 * J2 * dth1 * dth2 + J2 * dth2**2) * sin(th2) + g * (d2 * d2 * l1 * m2 * m2 / 2 + (d1 * d2 * d2 * m1 + J2 * l1) * m2 + J2 * d1 * m1) * sin(th1) - tau * (d2 * m2 * l1 * cos(th2) + d2 * d2 * m2 + J2)) / (2 * d2 * m2 * l1 * cos(th2) + d1 * d1 * m1 + d2 * d2 * m2 + l1 * l1 * m2 + J1 + J2) / (d2 * d2 * m2 + J2)
cost:
  Q: [1, 1, 0.1, 0.1]     # q
  R: [0.1]                # r
  Q_f: [1, 1, 0.1, 0.1]   # q_terminal
expansion:
  # Upright at rest, x_ref: the equilibrium the controller holds. Order 3: max |F~ - F|,
  # |G~ - G| = 4.1e-3 over |th1 - pi|, |th2| <= 0.25, |rates| <= 1 (2000 random points),
  # 5.7e-2 over 0.4 and 2 (order 5: 5.2e-4 there, but its compile fails: docs/newton.md,
  # "Peer models"). With AutoGenU's weights the optimal catch from 0.2 rad swings much
  # further (IPOPT on the exact model: |th1 - pi| up to 1.0 rad, rates up to 4.3 rad/s),
  # outside this model: bench/peer_models.py holds 0.05 rad, not 0.1 or 0.2.
  order: 3
  point: [pi, 0, 0, 0]
series:
  order: 8
controller:
  sample_time: 0.001      # sampling_time
  step_size: 1            # Algorithm 1 (offline_init) only
  algorithm: newton
  horizon: 1.0            # T_f
  terminal: weight        # phi = 1/2 (x - x_ref)' Q_terminal (x - x_ref)
constraints:
  u_min: [-5]
  u_max: [5]
validation:
  radius: [0.1, 0.1, 0.1, 0.1]
  duration: 5.0
  reference: [pi, 0, 0, 0]            # x_ref
  initial_state: [2.9415926535897931, 0, 0, 0]   # th1 = pi - 0.2
