# The same model with every definition inlined by hand (the reference for tests/test_definitions.py)
name: cstr
description: Klatt-Engell CSTR
states: [cA, cB, theta, thetaK]
inputs: [q, Qk]
parameters:
  k10: 1.287e12
  k20: 1.287e12
  k30: 9.043e9
  E1: 9758.3
  E2: 9758.3
  E3: 8560.0
  dHAB: 4.2
  dHBC: -11.0
  dHAD: -41.85
  rho: 0.9342
  Cp: 3.01
  kw: 4032.0
  AR: 0.215
  VR: 10.0
  mK: 5.0
  CPK: 2.0
  cA0: 5.1
  theta0: 104.9
dynamics:
  f:
    - q*(cA0 - cA) - k10*exp(-E1/(theta + 273.15))*cA - k30*exp(-E3/(theta + 273.15))*cA**2
    - -q*cB + k10*exp(-E1/(theta + 273.15))*cA - k20*exp(-E2/(theta + 273.15))*cB
    - q*(theta0 - theta) + kw*AR/(rho*Cp*VR)*(thetaK - theta) - (k10*exp(-E1/(theta + 273.15))*cA*dHAB + k20*exp(-E2/(theta + 273.15))*cB*dHBC + k30*exp(-E3/(theta + 273.15))*cA**2*dHAD)/(rho*Cp)
    - (Qk + kw*AR*(theta - thetaK))/(mK*CPK)
cost:
  Q: [1, 1, 0.01, 0.01]
  R: [1, 1.0e-6]
expansion:
  order: 2
  point: [2.14, 1.09, 114.2, 112.9]
series:
  order: 3
controller:
  sample_time: 1.0e-4
  step_size: 1
