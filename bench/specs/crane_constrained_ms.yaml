# GRAMPC's 2D crane with its path constraints hfct by multiple shooting (issue 20):
# tests/specs/crane_constrained.yaml with controller.shooting: multiple, nodes: 80 (one per
# sub-interval; the automatic 20 nodes end singular from the cold start at smoothing 20) and
# constraints.smoothing: 100 (at 20 the penalty's tail at the target, where h_1 = -0.05, is
# rho sigma(-1) = 8: the closed loop settles 0.156 away; at 100, rho sigma(-5) = 0.2: 0.0144
# at 10 s). bench/grampc_crane.py runs it beside GRAMPC's own closed loop.
# GRAMPC's 2D overhead crane, from grampc/grampc at commit
# 6ea171c54ab7ddf23e26a1b509fb494f039cb510:
#   examples/Crane_2D/probfct_CRANE_2D.c  (ffct: the model; lfct: the cost; Vfct empty)
#   examples/Crane_2D/config_CRANE_2D.cfg (x0, xdes, umin/umax, Thor, dt, TerminalCost = off)
#   examples/Crane_2D/main_CRANE_2D.c     (pSys: Q = diag(1, 2, 2, 1, 1, 4), R = diag(0.05, 0.05);
#                                          Tsim = 10 s)
# (after Kaepernick and Graichen, ACC 2013). States: cart position s, its rate, rope length
# l, its rate, rope angle phi, its rate; inputs: cart and hoist accelerations. GRAMPC's
# cost lfct is sum Q_i (x_i - xdes_i)^2 + R_j u_j^2 without the 1/2 of ours: the same
# weights scale the whole cost by 1/2, which leaves the optimum unchanged. With GRAMPC's
# three state inequalities hfct as path constraints (docs/constraints.md).
name: crane_constrained_ms
description: GRAMPC's 2D crane with its path constraints (hfct), |u| <= 2, Thor 2 s, Ts 2 ms
states: [s, ds, l, dl, phi, dphi]
inputs: [a_cart, a_rope]
parameters:
  g: 9.81                 # GRAV
dynamics:
  f:
    - ds
    - a_cart
    - dl
    - a_rope
    - dphi
    - -(g*sin(phi) + cos(phi)*a_cart + 2*dl*dphi)/l
cost:
  Q: [1, 2, 2, 1, 1, 4]   # pSys[0..5]
  R: [0.05, 0.05]         # pSys[6..7]
  Q_f: [0, 0, 0, 0, 0, 0] # TerminalCost = off (Vfct is empty)
expansion:
  # The hanging rest at GRAMPC's xdes: s does not enter the model (any value is exact),
  # l = 2 m is the rope length at the start and the target (1/l is analytic there, radius
  # 2 m), phi = 0 the load straight below. Order 3 (sin, cos and 1/l to third order): max
  # |F~ - F|, |G~ - G| = 3.2e-4 over |phi| <= 0.2, |l - 2| <= 0.1, |dl|, |dphi| <= 0.3, and
  # 7.9e-3 over 0.3, 0.3, 0.5 (2000 random points; order 4: 1.2e-3 there). GRAMPC's 4 m
  # traverse at |u| <= 2 stays in the first box (the rope length is held by a_rope).
  order: 3
  point: [2, 0, 2, 0, 0, 0]
series:
  order: 8
controller:
  sample_time: 0.002      # dt
  step_size: 1            # Algorithm 1 (offline_init) only
  algorithm: newton
  horizon: 2.0            # Thor
  terminal: weight        # with Q_f = 0: lam(T) = 0, GRAMPC's free end without terminal cost
  shooting: multiple
  intervals: 80
  nodes: 80
constraints:
  u_min: [-2, -2]         # umin
  u_max: [2, 2]           # umax
  # GRAMPC's hfct (probfct_CRANE_2D.c, pSys[8..10] = 0.2, 1.25, 0.3): the load's depth
  # cos(phi) l below the parabola 0.2 xpos^2 + 1.25, xpos = s + sin(phi) l, and |dphi| <= 0.3
  penalty: 30            # measured: 30 and 100 with smoothing 20, 1e3/1e4 quadratic: none converges
  smoothing: 100
  path: [cos(phi)*l - 0.2*(s + sin(phi)*l)**2 - 1.25, dphi - 0.3, -dphi - 0.3]
validation:
  radius: [0.2, 0.1, 0.1, 0.1, 0.05, 0.05]
  duration: 10.0          # Tsim
  reference: [2, 0, 2, 0, 0, 0]      # xdes
  initial_state: [-2, 0, 2, 0, 0, 0] # x0: the 4 m traverse
