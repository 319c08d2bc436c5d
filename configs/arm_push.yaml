# The tabletop push task (SafetyFilter/ArmPush-v0): the KUKA iiwa 7-DoF (pybullet_data/kuka_iiwa/model.urdf,
# inertias from the URDF file, fixed base on table/table.urdf) pushes a 5 cm cube to a target, joint torques.
# State [q1..q7, q1_dot..q7_dot] (joint angles and rates, URDF joint frames); input: absolute joint torques.
# The goal x* is the posture where the push ends and the expert settles: q* = [0, 0.8398, 0, -1.6353, 0,
# 0.6665, 0] rad (tool 0.2 m above the table, pointing down), at rest; u* = g(q*) (gravity compensation).
# The model is the Pinocchio linearization at (q*, 0) written by
# `python -m sim.envs.arm_push --out configs/arm_push_model.json`; x_goal and u_goal come from that file.
plant: arm_push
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
model: {kind: file, path: arm_push_model.json}
# Bryson's rule, as configs/arm.yaml: 0.05 rad and 0.5 rad/s acceptable deviation per joint; torque
# deviation 10 % of the limit.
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
  # horizon: 0 (the one-step filter). Measured: 25 inputs × hold 4 certify 87.5 % of a box around q* holding
  # the expert's unfiltered push (safety-filter coverage, 40 samples; S: 0 %), but along that push the
  # predictive decisions cost p50 125 ms / p99 231 ms (recovery QP), far beyond the 4.2 ms period.
fallback:
  threshold: 3.0                  # ||u_pi - u_lqr||_R: e.g. 30 % of one joint's torque limit
  hysteresis: 10                  # steps (about 42 ms)
