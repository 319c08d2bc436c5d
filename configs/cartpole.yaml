# PyBullet cart-pole (pybullet_data/cartpole.urdf), force on the cart.
# Frames: x along the rail (+x), theta about +y with theta = 0 upright and +theta tipping the pole toward +x.
# The plant in sim/ has its hidden link damping removed, so the analytic model below is exact.
plant: cartpole
dt: 0.004166666666666667          # control period, s (240 Hz, one physics step per control step)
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
state_limits:                     # track half-length 2.4 m; the pole must stay within 0.8 rad
  lower: [-2.4, null, -0.8, null]
  upper: [2.4, null, 0.8, null]
barrier:
  gamma: 0.05                     # h(x+) >= (1 - gamma) h(x): h may shrink 5 % per step (time constant ~80 ms)
  margin: 0.95                    # fraction of the largest admissible level
  robustness: 0.001               # delta: h(x+) >= (1 - gamma) h(x) + delta c, a band for one-step model error
  horizon: 25                     # predictive filter (safety-filter coverage): 25 planned inputs ...
  hold: 10                        # ... each after the first held 10 periods: the plan spans 1.0 s; certifies 53 % of |x| <= 2.4, |xd| <= 2, |th| <= 0.8, |thd| <= 2 (S: 1.7 %)
fallback:
  threshold: 3.0                  # ||u_pi - u_lqr||_R; with R = 1/(3 N)^2 this is 9 N
  hysteresis: 10                  # steps (about 42 ms)
service:
  robot: cartpole
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
  deadline: 0.02                  # s
