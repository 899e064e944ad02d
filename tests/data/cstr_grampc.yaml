# GRAMPC's Reactor_CSTR example (Rothfuss, Rudolph, Zeitz 1996) in GRAMPC's own units:
# concentrations in mol/m^3 (~1e3), temperatures in deg C (~1e2), time in hours, cooling
# power u2 in kJ/h (-9000..0), feed flow u1 in 1/h (3..35). Badly scaled on purpose: the
# tests compile it (it must work) and variants of it that overflow (they must say so).
name: cstr_grampc
description: GRAMPC Reactor_CSTR, unscaled (mol/m^3, deg C, kJ/h, h)
states: [cA, cB, theta, thetaK]
inputs: [u1, u2]
parameters:
  k10: 1.287e12      # 1/h, A -> B
  k20: 9.043e6       # m^3/(mol h), 2A -> D
  E1: 9758.3         # K
  E2: 8560.0         # K
  alpha: 30.828      # 1/h
  beta: 86.688       # 1/h
  gamma: 0.1         # K/kJ
  delta: 3.522e-4    # m^3 K/kJ
  theta0: 104.9      # deg C
  cA0: 5.1e3         # mol/m^3
  H1: 4.2            # kJ/mol
  H2: -11.0
  H3: -41.85
dynamics:
  f:
    - -k10*exp(-E1/(theta + 273.15))*cA - k20*exp(-E2/(theta + 273.15))*cA**2 + u1*(cA0 - cA)
    - k10*exp(-E1/(theta + 273.15))*(cA - cB) - u1*cB
    - -delta*(k10*exp(-E1/(theta + 273.15))*(H1*cA + H2*cB) + k20*exp(-E2/(theta + 273.15))*H3*cA**2) + u1*(theta0 - theta) + alpha*(thetaK - theta)
    - gamma*u2 + beta*(theta - thetaK)
cost:
  Q: [1, 1, 1, 1]
  R: [1, 1]
expansion:
  order: 3
  point: [1370, 950, 110, 108.6]   # GRAMPC's set point xdes
series:
  order: 6
controller:
  sample_time: 2.7777777777777777e-4   # 1 s in hours
  step_size: 10
  tolerance: 1.0e-3
