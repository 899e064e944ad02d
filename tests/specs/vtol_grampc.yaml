# GRAMPC's VTOL aircraft, from grampc/grampc at commit
# 6ea171c54ab7ddf23e26a1b509fb494f039cb510:
#   examples/VTOL/probfct_VTOL.c (ffct: the model, after Sastry, Nonlinear Systems, 2013;
#                                 lfct, Vfct: the cost)
#   examples/VTOL/main_VTOL.c    (pSys = [eps, Q_f (6), Q (6), R (2)] = [0.1, 1 x 6, 1 x 6,
#                                 0.01, 0.01]; umin = [0, -6], umax = [3, 6]; udes = [1, 0];
#                                 Thor = 2.5 s; dt = 2 ms; Nhor = 40; x0, xdes; Tsim = 8 s)
# In GRAMPC's units (gravity 1). States: position x, its rate, height y, its rate, roll
# theta, its rate; inputs: thrust u1 and rolling moment u2 (eps: the coupling of u2 into
# the translation). GRAMPC's cost sum q_i e_i^2 has no 1/2; the same weights scale all of it
# by 1/2 (the optimum is unchanged). udes is cost.u_ref. Not GRAMPC's: its scenario is a
# set-point change from x0 = (100/9.81, 0, 200/9.81, 0, 0, 0) to xdes = (0, 0, 100/9.81, 0, 0, 0);
# this validation section follows a circle instead (radius 1 about xdes, 0.5 rad/s), and
# bench/peer_models.py runs both.
name: vtol_grampc
description: GRAMPC's VTOL (Sastry), its weights and box, Thor 2.5 s, Ts 2 ms, on a circle
states: [x, dx, y, dy, theta, dtheta]
inputs: [u1, u2]
parameters:
  eps: 0.1                # pSys[0]
  yc: 100/9.81            # xdes[2], the circle's centre height
  rc: 1                   # circle radius
  w: 0.5                  # circle rate, rad/s (centripetal acceleration rc w^2 = 0.25 g)
dynamics:
  f:
    - dx
    - -sin(theta)*u1 + eps*cos(theta)*u2
    - dy
    - -1 + cos(theta)*u1 + eps*sin(theta)*u2
    - dtheta
    - u2
cost:
  Q: [1, 1, 1, 1, 1, 1]       # pCost[6..11]
  R: [0.01, 0.01]             # pCost[12..13]
  Q_f: [1, 1, 1, 1, 1, 1]     # pCost[0..5]
  u_ref: [1, 0]               # udes: hover thrust
expansion:
  # The hover equilibrium at xdes. Only theta enters the model nonlinearly (sin, cos); x,
  # y and the rates enter linearly, so the point's x and y are immaterial. Order 4: sin
  # and cos of theta to fourth order err by < 3e-4 at |theta| = 0.5 (the circle's tilt is
  # atan(0.25) = 0.245 rad). GRAMPC's set-point change is out of reach of any Taylor model
  # about hover: its optimal path on the exact model tilts to 2.04 rad (IPOPT, docs/newton.md,
  # "Peer models").
  order: 4
  point: [0, 0, yc, 0, 0, 0]
series:
  order: 8
controller:
  sample_time: 0.002      # dt
  step_size: 1            # Algorithm 1 (offline_init) only
  algorithm: newton
  horizon: 2.5            # Thor
  terminal: weight
  shooting: single        # rho T = 25 > 10 asks for multiple shooting, which takes no box yet;
                          # single shooting does not converge over this horizon (docs/newton.md)
constraints:
  u_min: [0, -6]          # umin
  u_max: [3, 6]           # umax
validation:
  radius: [0.2, 0.1, 0.2, 0.1, 0.1, 0.1]
  duration: 12.6          # one lap, 4 pi s
  # The circle, and the roll that holds it with eps = 0 (tan theta = -xddot / (1 + yddot)),
  # with its rate in closed form (a = rc w^2): not an exact trajectory (the eps u2 terms),
  # which validate notes.
  reference:
    - rc*cos(w*t)
    - -rc*w*sin(w*t)
    - yc + rc*sin(w*t)
    - rc*w*cos(w*t)
    - atan2(rc*w**2*cos(w*t), 1 - rc*w**2*sin(w*t))
    - rc*w**2*w*(rc*w**2 - sin(w*t))/(1 - 2*rc*w**2*sin(w*t) + rc**2*w**4)
