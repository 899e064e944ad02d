# bench/specs/hexacopter_helix.yaml without the thrust box and started on the reference at
# t = 0 (x0 = xyz_ref(0) and its derivative): the tracking half of issue 19's helix line,
# apart from the cold start from the ground (which fails with the box: docs/newton.md).
name: hexacopter_helix_free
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
validation:
  # AutoGenU's time-variant reference: xyz_ref = [sin 2t, 1 - cos 2t, z_ref + 2 sin t],
  # the velocities its time derivative, the angles and their rates 0; z_ref = 5
  reference: [sin(2*t), 1 - cos(2*t), 5 + 2*sin(t), 0, 0, 0, 2*cos(2*t), 2*sin(2*t), 2*cos(t), 0, 0, 0]
  initial_state: [0, 0, 5, 0, 0, 0, 2, 0, 2, 0, 0, 0]   # on the reference at t = 0
  duration: 10.0                                        # simulation_time
