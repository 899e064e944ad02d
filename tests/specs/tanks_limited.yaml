# specs/coupled_tanks.yaml with pump voltages limited to 0 <= u <= 3 V (a pump cannot run backwards)
# Two water tanks in cascade, each with its own pump: tank 1 drains into tank 2 and
# tank 2 drains out (Torricelli outflows a*sqrt(2 g h)). Fully actuated, so any constant
# positive pair of levels is an equilibrium (u1 = a1 sqrt(2 g h1)/k1, u2 = ...). The outflows
# damp the levels (d outflow/dh = 1.2 to 1.6 1/s near 0.5 m), so Algorithm 3's integral
# action on lam settles instead of oscillating (error time constant about 1.5 s).
name: tanks_limited
description: Two cascaded tanks, pumps limited to 0..3 V
states: [h1, h2]
inputs: [u1, u2]
parameters:
  A: 0.001        # tank cross-section, m^2
  a1: 4.0e-4      # outlet of tank 1 into tank 2, m^2
  a2: 5.0e-4      # outlet of tank 2, m^2
  k1: 5.0e-4      # pump gain, m^3/(s V)
  k2: 5.0e-4
  g: 9.81
dynamics:
  f:
    - (k1*u1 - a1*sqrt(2*g*h1)) / A
    - (k2*u2 + a1*sqrt(2*g*h1) - a2*sqrt(2*g*h2)) / A
cost:
  Q: [1, 1]
  R: [0.25, 0.25]      # M = G R^-1 G^T = (k/A)^2 / R = I
expansion:
  order: 3
  point: [0.5, 0.5]     # levels must stay positive: sqrt is not analytic at 0
series:
  order: 6
controller:
  sample_time: 0.01
  step_size: 10         # per-step loop gain Ts*mu*m^2 = 0.1 with m = 1 (M = I)
  tolerance: 1.0e-3
  max_iterations: 100000
  algorithm: simplified
validation:
  radius: [0.05, 0.05]
  samples: 4
  duration: 1.0
  reference: [0.55, 0.45]
constraints:
  u_min: [0, 0]
  u_max: [3, 3]
