# algorithm newton on AutoGenU's hexacopter (issue 10: climbing 0.5 m to hover, horizon 1 s);
# the rest of this header is bench/specs/hexacopter.yaml's.
# AutoGenU's hexacopter (autogenu-jupyter, hexacopter example): position X, Y, Z, Euler
# angles phi, theta, psi and their rates; six rotor thrusts. Parameters and weights from
# its notebook. Used to time `gdnmpc-gen validate` on a 12-state model (issue 8) and by
# the newton work to come; Algorithm 3 cannot see the position errors (M is zero there).
name: hexacopter_newton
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
  u_ref: [m*g/6, m*g/6, m*g/6, m*g/6, m*g/6, m*g/6]   # hover thrust
expansion:
  order: 3
  point: [0, 0, 5, 0, 0, 0, 0, 0, 0, 0, 0, 0]
series:
  order: 6
controller:
  sample_time: 0.01
  step_size: 5.0e-07
  algorithm: newton
  horizon: 1.0
  # weight (Q_f = Q): the hard terminal asks x(T) = r for the yaw too, which the yaw torque
  # (k = 1.6e-9) cannot reach in 1 s (docs/newton.md, multiple shooting)
  terminal: weight
  # rho T = 36 > 10: multiple shooting (automatic), 10 nodes of 2 sub-intervals; h = 50 ms
  # (the automatic estimate caps at h = Ts: 5x the cost for the same closed loop to 3 digits)
  intervals: 20
validation:
  radius: 0.05
  samples: 3
  duration: 1.0
