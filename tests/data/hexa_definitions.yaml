# Uses definitions:; tests/test_definitions.py compiles it next to the hand-inlined twin
# Not tuned for closed-loop validation (hover needs a large thrust at x-bar = 0): it is
# here for the compile-equivalence test only.
name: hexa
description: Planar hexacopter, rotor thrusts as inputs
states: [y, vy, z, vz, phi, p]
inputs: [w1, w2, w3, w4, w5, w6]
parameters:
  b: 3.0e-5
  l: 0.3
  mass: 1.5
  g: 9.81
  Ixx: 0.02
definitions:
  U1: b*(w1 + w2 + w3 + w4 + w5 + w6)
  U2: b*l*(-w1 - w2/2 + w3/2 + w4 + w5/2 - w6/2)
  tilt: sin(phi)
dynamics:
  f:
    - vy
    - -tilt*U1/mass
    - vz
    - cos(phi)*U1/mass - g
    - p
    - U2/Ixx
cost:
  Q: [1, 1, 1, 1, 1, 1]
  R: [1, 1, 1, 1, 1, 1]
expansion:
  order: 2
series:
  order: 3
controller:
  sample_time: 0.01
  step_size: 1
