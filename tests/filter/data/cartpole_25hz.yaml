# Test config (issue 14): the cart-pole model at 25 Hz with |theta| <= 0.2 rad.
# Frames: x along the rail (+x), theta about +y with theta = 0 upright and +theta tipping the pole toward +x.
# The plant in sim/ has its hidden link damping removed, so the analytic model below is exact.
plant: cartpole
dt: 0.04                          # control period, s (25 Hz)
states:
  - {name: x, unit: m}
  - {name: x_dot, unit: m/s}
  - {name: theta, unit: rad}
  - {name: theta_dot, unit: rad/s}
inputs:
  - {name: force, unit: N}
model:
  kind: cartpole
  cart_mass: 1.0                  # kg
  pole_mass: 0.1                  # kg
  pole_com: 0.5                   # hinge to pole centre of mass, m
  pole_inertia: 0.008354166666666667  # about the COM, kg*m^2: PyBullet recomputes it from the box, m(w^2+h^2)/12
  gravity: 9.81                   # m/s^2
x_goal: [0.0, 0.0, 0.0, 0.0]
u_goal: [0.0]
# Bryson's rule: the largest acceptable deviation of each channel, in its unit.
Q: {bryson: [1.0, 1.0, 0.3, 1.0]}
R: {bryson: [3.0]}
input_limits: {lower: [-10.0], upper: [10.0]}
state_limits:                     # issue 14's 25 Hz case: |x|, |x_dot|, |theta_dot| <= 2, |theta| <= 0.2
  lower: [-2.0, -2.0, -0.2, -2.0]
  upper: [2.0, 2.0, 0.2, 2.0]
barrier:
  gamma: 0.05                     # h(x+) >= (1 - gamma) h(x): h may shrink 5 % per step (time constant ~80 ms)
  margin: 0.95                    # fraction of the largest admissible level
  robustness: 0.001               # delta: h(x+) >= (1 - gamma) h(x) + delta c, a band for one-step model error
  horizon: 50                     # predictive filter: 50 inputs of 40 ms (2 s)
  hold: 1
fallback:
  threshold: 3.0                  # ||u_pi - u_lqr||_R; with R = 1/(3 N)^2 this is 9 N
  hysteresis: 10                  # steps (about 42 ms)
service:
  robot: cartpole
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
  deadline: 0.02                  # s
