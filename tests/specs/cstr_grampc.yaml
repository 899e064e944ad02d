# GRAMPC's CSTR example (examples/Reactor_CSTR/probfct_REACTOR_CSTR.c, after Rothfuss,
# Rudolph and Zeitz 1996): concentrations cA, cB in mol/m^3, reactor and jacket
# temperatures theta, thetaK in degC, time in hours. Inputs: the normalised flow q in 1/h
# and the jacket heat flow Qk, here in MJ/h (GRAMPC uses kJ/h: its p6 = 0.1 K/kJ becomes
# 100 K/MJ), so GRAMPC's bounds 3 <= q <= 35, -9000 <= Qk <= 0 kJ/h read -9 <= Qk <= 0.
# Parameters are GRAMPC's pSys[0..12] (pSys[13] = 1 is a time scale and is dropped).
name: cstr_grampc
description: GRAMPC's CSTR (Rothfuss, Rudolph, Zeitz) with GRAMPC's input bounds
states: [cA, cB, theta, thetaK]
inputs: [q, Qk]
parameters:
  k10: 1.287e12
  k30: 9.043e6
  E1: 9758.3
  E3: 8560.0
  a34: 30.828        # pSys[4], 1/h
  a43: 86.688        # pSys[5], 1/h
  bK: 100.0          # pSys[6] = 0.1 K/kJ, per MJ
  h0: 3.522e-4       # pSys[7]
  theta0: 104.9      # pSys[8], degC
  cA0: 5100.0        # pSys[9], mol/m^3
  dHAB: 4.2          # pSys[10..12]
  dHBC: -11.0
  dHAD: -41.85
dynamics:
  f:
    - -k30*exp(-E3/(273.15 + theta))*cA**2 + q*(cA0 - cA) - k10*exp(-E1/(273.15 + theta))*cA
    - k10*exp(-E1/(273.15 + theta))*cA - k10*exp(-E1/(273.15 + theta))*cB - q*cB
    - -h0*(k10*exp(-E1/(273.15 + theta))*(dHAB*cA + dHBC*cB) + k30*exp(-E3/(273.15 + theta))*dHAD*cA**2) + q*(theta0 - theta) + a34*(thetaK - theta)
    - bK*Qk + a43*(theta - thetaK)
cost:
  Q: [1.0e-6, 1.0e-6, 1.0e-4, 1.0e-4]
  R: [1, 1]
  Q_f: [4.0e-6, 4.0e-6, 4.0e-4, 4.0e-4]   # 1/scale^2 with GRAMPC's xScale (500, 500, 50, 50)
expansion:
  order: 2
  point: [1370, 950, 110, 108.6]         # GRAMPC's setpoint xdes
series:
  order: 3
controller:
  sample_time: 2.777777777777778e-4       # 1 s in hours, GRAMPC's dt
  step_size: 1.0e-5
  algorithm: simplified
constraints:
  u_min: [3, -9]
  u_max: [35, 0]
validation:
  duration: 0.1
  reference: [1370, 950, 110, 108.6]
