# AutoGenU's hexacopter OCP (autogenu-jupyter, OCP_hexacopter): positions, Euler angles and
# their rates; six rotor thrusts. Q and R are its weights; hover at Z = z_ref. At Ts = 0.01 the
# step size 100 diverges in the offline iteration (the safe step is ~6e-6): the C self-test must
# not take its golden offline_init vectors from that iteration.
name: hexacopter
description: AutoGenU hexacopter (12 states, 6 rotor thrusts)
states: [X, Y, Z, phi, theta, psi, dX, dY, dZ, dphi, dtheta, dpsi]
inputs: [u0, u1, u2, u3, u4, u5]
parameters: {m: 1.44, l: 0.23, k: 1.6e-09, Ixx: 0.0348, Iyy: 0.0459, Izz: 0.0977, gamma: 0.01, z_ref: 5, g: 9.80665}
dynamics:
  f:
    - dX
    - dY
    - dZ
    - dphi
    - dtheta
    - dpsi
    - (u0 + u1 + u2 + u3 + u4 + u5)/m*(sin(phi)*sin(psi) + cos(psi)*cos(phi)*sin(theta))
    - (u0 + u1 + u2 + u3 + u4 + u5)/m*(-sin(phi)*cos(psi) + sin(psi)*cos(phi)*sin(theta))
    - -g + cos(phi)*cos(theta)*(u0 + u1 + u2 + u3 + u4 + u5)/m
    - l/Ixx*(-u1 - u2/2 + u3/2 + u4 + u5/2 - u0/2) + (Iyy - Izz)/Ixx*dtheta*dpsi
    - l/Iyy*sqrt(3)/2*(u2 + u3 - u5 - u0) + (Izz - Ixx)/Iyy*dpsi*dphi
    - (Ixx - Iyy)/Izz*dtheta*dphi + (-gamma*dpsi + k*(u1 + u3 + u5 - u0 - u2 - u4))/Izz
cost:
  Q: [1, 1, 1, 0.01, 0.01, 0, 0.01, 0.01, 0.01, 0.1, 0.1, 0.001]
  R: [0.01, 0.01, 0.01, 0.01, 0.01, 0.01]
  Q_f: [1, 1, 1, 0.01, 0.01, 0, 0.01, 0.01, 0.01, 0.1, 0.1, 0.001]
expansion: {order: 2, point: [0, 0, z_ref, 0, 0, 0, 0, 0, 0, 0, 0, 0]}
series: {order: 4}
controller: {sample_time: 0.01, step_size: 100, tolerance: 1.0e-3}
