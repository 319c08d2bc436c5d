# KUKA iiwa 7-DoF (pybullet_data/kuka_iiwa/model.urdf, fixed base on table/table.urdf), joint torques.
# State [q1..q7, q1_dot..q7_dot] (joint angles and rates, URDF joint frames); input: absolute joint torques.
# The model is the numerical linearization written by `python -m sim.linearize arm --out configs/arm_model.json`
# at q* = [0, 0.6, 0, -1.2, 0, 0.8, 0] rad, u* = g(q*) (gravity compensation); x_goal and u_goal come
# from that file. sim/ zeroes the URDF joint damping and the link damping, so the model has no damping.
plant: arm
dt: 0.004166666666666667          # control period, s (240 Hz, one physics step per control step)
states:
  - {name: q1, unit: rad}
  - {name: q2, unit: rad}
  - {name: q3, unit: rad}
  - {name: q4, unit: rad}
  - {name: q5, unit: rad}
  - {name: q6, unit: rad}
  - {name: q7, unit: rad}
  - {name: q1_dot, unit: rad/s}
  - {name: q2_dot, unit: rad/s}
  - {name: q3_dot, unit: rad/s}
  - {name: q4_dot, unit: rad/s}
  - {name: q5_dot, unit: rad/s}
  - {name: q6_dot, unit: rad/s}
  - {name: q7_dot, unit: rad/s}
inputs:
  - {name: tau1, unit: N*m}
  - {name: tau2, unit: N*m}
  - {name: tau3, unit: N*m}
  - {name: tau4, unit: N*m}
  - {name: tau5, unit: N*m}
  - {name: tau6, unit: N*m}
  - {name: tau7, unit: N*m}
model: {kind: file, path: arm_model.json}
# Bryson's rule: 0.05 rad and 0.5 rad/s acceptable deviation per joint; torque deviation 10 % of the limit.
# With these, saturated LQR brings the arm back within 1e-3 rad 0.58 s after a 0.1 s, 50 N push on link 7.
Q: {bryson: [0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5]}
R: {bryson: [32.0, 32.0, 17.6, 17.6, 11.0, 4.0, 4.0]}
input_limits:                     # iiwa 14 joint torque limits, N*m
  lower: [-320.0, -320.0, -176.0, -176.0, -110.0, -40.0, -40.0]
  upper: [320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0]
state_limits:                     # URDF joint position limits (rad) and iiwa 14 velocity limits (rad/s)
  lower: [-2.96705972839, -2.09439510239, -2.96705972839, -2.09439510239, -2.96705972839, -2.09439510239,
          -3.05432619099, -1.48, -1.48, -1.75, -1.31, -2.27, -2.36, -2.36]
  upper: [2.96705972839, 2.09439510239, 2.96705972839, 2.09439510239, 2.96705972839, 2.09439510239,
          3.05432619099, 1.48, 1.48, 1.75, 1.31, 2.27, 2.36, 2.36]
barrier:
  gamma: 0.05                     # h(x+) >= (1 - gamma) h(x): h may shrink 5 % per step (time constant ~80 ms)
  margin: 0.95                    # fraction of the largest admissible level
  robustness: 0.005               # delta: h(x+) >= (1 - gamma) h(x) + delta c, a band for one-step model error
  horizon: 25                     # predictive filter (safety-filter coverage): 25 planned inputs ...
  hold: 4                        # ... each after the first held 4 periods: the plan spans 0.40 s; certifies 100 % of +-0.3 rad / +-1 rad/s around q* (S: 0 %)
  qp_every_period: false          # the planning QP constrains each held input's last state only (see arm_push.yaml)
fallback:
  threshold: 3.0                  # ||u_pi - u_lqr||_R: e.g. 30 % of one joint's torque limit
  hysteresis: 10                  # steps (about 42 ms)
service:
  robot: arm
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
  deadline: 0.02                  # s
