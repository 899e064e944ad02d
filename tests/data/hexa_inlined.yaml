# The same model with every definition inlined by hand (the reference for tests/test_definitions.py)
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
dynamics:
  f:
    - vy
    - -sin(phi)*b*(w1 + w2 + w3 + w4 + w5 + w6)/mass
    - vz
    - cos(phi)*b*(w1 + w2 + w3 + w4 + w5 + w6)/mass - g
    - p
    - b*l*(-w1 - w2/2 + w3/2 + w4 + w5/2 - w6/2)/Ixx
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
