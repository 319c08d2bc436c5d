# A 1 kg point mass in 3-D (three double integrators): the smallest multi-input plant.
# Frame: world axes x, y, z (gravity compensated by the robot's own controller); force on the mass.
plant: point3d
dt: 0.01                          # control period, s
states:
  - {name: x, unit: m}
  - {name: y, unit: m}
  - {name: z, unit: m}
  - {name: x_dot, unit: m/s}
  - {name: y_dot, unit: m/s}
  - {name: z_dot, unit: m/s}
inputs:
  - {name: f_x, unit: N}
  - {name: f_y, unit: N}
  - {name: f_z, unit: N}
model:
  kind: matrices                  # continuous-time: d/dt [p; v] = [[0, I], [0, 0]] [p; v] + [[0], [I / m]] f
  A: [[0, 0, 0, 1, 0, 0], [0, 0, 0, 0, 1, 0], [0, 0, 0, 0, 0, 1],
      [0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]]
  B: [[0, 0, 0], [0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
x_goal: [0.0, 0.0, 0.5, 0.0, 0.0, 0.0]
u_goal: [0.0, 0.0, 0.0]
Q: {bryson: [0.1, 0.1, 0.1, 0.5, 0.5, 0.5]}
R: {bryson: [2.0, 2.0, 2.0]}
input_limits: {lower: [-5.0, -5.0, -5.0], upper: [5.0, 5.0, 5.0]}
state_limits:
  lower: [-0.3, -0.3, 0.2, -1.0, -1.0, -1.0]
  upper: [0.3, 0.3, 0.8, 1.0, 1.0, 1.0]
barrier: {gamma: 0.1, margin: 0.95}
fallback: {threshold: 4.0, hysteresis: 5}
service: {robot: point3d, listen: ["tcp/127.0.0.1:7448"]}
