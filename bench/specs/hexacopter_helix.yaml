# AutoGenU's hexacopter flying its own reference trajectory (issue 19), from
# mayataka/autogenu-jupyter hexacopter.ipynb (the commit of tests/specs/hexacopter_newton.yaml):
# its model (exact: `expansion: exact`), weights q = q_terminal, r, u_ref = m g / 6, T_f = 1 s,
# its thrust bounds 0.144 <= u_i <= 6 as a box (AutoGenU: a log barrier with epsilon 0.01),
# its helix reference from rest at the origin over 10 s. Ts = 10 ms (AutoGenU samples at
# 1 ms; our T/Ts cap would allow 557 sub-intervals there). Every other knob at its default.
# The controller tracks the moving reference through the preview form (`gdnmpc-gen
# simulate` passes x_ref at the INTERVALS + 1 nodes). bench/hexacopter_helix.py runs it
# beside acados SQP-RTI on the same OCP (per-stage yref).
name: hexacopter_helix
states: [X, Y, Z, phi, theta, psi, dX, dY, dZ, dphi, dtheta, dpsi]
inputs: [u1, u2, u3, u4, u5, u6]
parameters:
  m: 1.44
  l: 0.23
  k: 1.6e-09
  Ixx: 0.0348
  Iyy: 0.0459
  Izz: 0.0977
  gamma: 0.01
  g: 9.80665
dynamics:
  f:
    - dX
    - dY
    - dZ
    - dphi
    - dtheta
    - dpsi
    - (cos(psi)*sin(theta)*cos(phi) + sin(psi)*sin(phi))*(u1 + u2 + u3 + u4 + u5 + u6)/m
    - (sin(psi)*sin(theta)*cos(phi) - cos(psi)*sin(phi))*(u1 + u2 + u3 + u4 + u5 + u6)/m
    - -g + cos(phi)*cos(theta)*(u1 + u2 + u3 + u4 + u5 + u6)/m
    - (Iyy - Izz)/Ixx*dtheta*dpsi + l*(-u1/2 - u2 - u3/2 + u4/2 + u5 + u6/2)/Ixx
    - (Izz - Ixx)/Iyy*dphi*dpsi + l*(-sqrt(3)/2*u1 + sqrt(3)/2*u3 + sqrt(3)/2*u4 - sqrt(3)/2*u6)/Iyy
    - (Ixx - Iyy)/Izz*dphi*dtheta + (k*(-u1 + u2 - u3 + u4 - u5 + u6) - gamma*dpsi)/Izz
cost:
  Q: [1, 1, 1, 0.01, 0.01, 0, 0.01, 0.01, 0.01, 0.1, 0.1, 0.001]
  R: [0.01, 0.01, 0.01, 0.01, 0.01, 0.01]
  Q_f: [1, 1, 1, 0.01, 0.01, 0, 0.01, 0.01, 0.01, 0.1, 0.1, 0.001]   # Q_f = Q (AutoGenU's)
  u_ref: [m*g/6, m*g/6, m*g/6, m*g/6, m*g/6, m*g/6]   # hover thrust
expansion: exact        # the model itself: the helix climbs 5 m and rolls out of any Taylor box
series:
  order: 6
controller:
  sample_time: 0.01
  step_size: 5.0e-07
  algorithm: newton
  horizon: 1.0
constraints:
  u_min: [0.144, 0.144, 0.144, 0.144, 0.144, 0.144]   # u_min (AutoGenU: a log barrier, epsilon 0.01)
  u_max: [6, 6, 6, 6, 6, 6]                           # u_max
validation:
  # AutoGenU's time-variant reference: xyz_ref = [sin 2t, 1 - cos 2t, z_ref + 2 sin t],
  # the velocities its time derivative, the angles and their rates 0; z_ref = 5
  reference: [sin(2*t), 1 - cos(2*t), 5 + 2*sin(t), 0, 0, 0, 2*cos(2*t), 2*sin(2*t), 2*cos(t), 0, 0, 0]
  initial_state: [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]   # AutoGenU's: at rest on the ground
  duration: 10.0                                        # simulation_time
