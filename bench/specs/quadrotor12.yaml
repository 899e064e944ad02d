name: quadrotor12
description: Full 12-state quadrotor (position, velocity, Euler angles, body rates); benchmark only
states: [px, py, pz, vx, vy, vz, phi, theta, psi, p, q, r]
inputs: [T, tx, ty, tz]
parameters: {m: 1.2, g: 9.81, Ix: 0.011, Iy: 0.011, Iz: 0.021}
dynamics:
  f:
    - vx
    - vy
    - vz
    - (cos(phi)*sin(theta)*cos(psi) + sin(phi)*sin(psi)) * T / m
    - (cos(phi)*sin(theta)*sin(psi) - sin(phi)*cos(psi)) * T / m
    - cos(phi)*cos(theta) * T / m - g
    - p + q*sin(phi)*tan(theta) + r*cos(phi)*tan(theta)
    - q*cos(phi) - r*sin(phi)
    - q*sin(phi)/cos(theta) + r*cos(phi)/cos(theta)
    - ((Iy - Iz)/Ix)*q*r + tx/Ix
    - ((Iz - Ix)/Iy)*p*r + ty/Iy
    - ((Ix - Iy)/Iz)*p*q + tz/Iz
cost:
  Q: [1, 1, 1, 0.1, 0.1, 0.1, 1, 1, 1, 0.1, 0.1, 0.1]
  R: [1, 10, 10, 10]
expansion:
  order: 3
  point: [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
series:
  order: 10
controller:
  sample_time: 0.002
  step_size: 50
