# The tabletop push task (SafetyFilter/ArmPush-v0): the KUKA iiwa 7-DoF (pybullet_data/kuka_iiwa/model.urdf,
# inertias from the URDF file, fixed base on table/table.urdf) pushes a 5 cm cube to a target, joint torques.
# State [q1..q7, q1_dot..q7_dot] (joint angles and rates, URDF joint frames); input: absolute joint torques.
# The goal x* is the posture where the push ends and the expert settles: q* = [0, 0.8398, 0, -1.6353, 0,
# 0.6665, 0] rad (tool 0.2 m above the table, pointing down), at rest; u* = g(q*) (gravity compensation,
# computed from the URDF at load).
# The model is the arm's rigid-body dynamics (Pinocchio) in acceleration coordinates (filter/dynamics.py):
# with a = M(q)^-1 (tau - n(q, qdot)) the arm is an exact double integrator anywhere, so LQR, S and the
# predictive filter are designed on it, and each decision's acceleration is applied as the torque
# M(q) a + n(q, qdot) at the measured state. kuka_iiwa.urdf is an unmodified copy of pybullet_data's
# kuka_iiwa/model.urdf (BSD-2-Clause licence of Robert Krug & Todor Stoyanov, AASS, in the file's header),
# shipped so that the filter needs no pybullet; only its kinematics and inertias are read.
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
model:
  kind: rigid_body
  urdf: kuka_iiwa.urdf
  # the acceleration box gives every joint the same share of its authority at q* (torque limit / M_jj(q*)),
  # sized on states of the box below: sampled, 20.3 %; kept: 90 % of that, i.e. 18.3 %, |a| <= [33.9, 28.5,
  # 58.2, 59.8, 1670, 836, 7320] rad/s^2 (the wrist's inertia is ~1e-3 of the shoulder's)
  samples: 20000
  box_margin: 0.9
  # the external-torque observer (filter.dynamics.TorqueObserver), gain 1: the last period's residual. Without
  # it a 20 N, 0.1 s push on link 7 spun joint 6 up to 2.8-3.7x its velocity limit, filtered or not (3 seeds).
  # The predictive filter also keeps each plan's first state in the box should the estimate be gone within the
  # period (PredictiveFilter.release: the end of a push), see the rate limits below.
  observer: 1.0
  # The table (model.table, filter/dynamics.py): the four corners of the flange end of link 7's collision box
  # (PyBullet's local AABB of the link, fitted to 1e-7 m from getAABB at 40 configurations and rounded outward
  # to 0.1 mm), kept above the surface (z = 0 in the URDF's base frame) by their exact heights at every
  # predicted state. Wherever link 7 points down their lowest is the bottom of the AABB by which the env flags
  # link_below_table, 0-0.2 mm below it (tests/sim/envs/test_arm_push_filter.py). S by their heights
  # linearized at q*, with the margin that bounds the error over S (the level 48.9 -> 10.2), and plans end in
  # S_T (V <= 48.9) with the LQR continuation above the table until S. The tool point alone (0.8 cm clearance,
  # before) let a tilted flange reach below it: a dive of the lowest corner, filtered, put link 7 below the
  # table on 197 of 600 PyBullet steps with it, 0 with the corners (tests/filter/test_state_rows.py). Links 5
  # and 6 are not listed: over the expert's pushes their AABBs stay >= 3.7 cm above the table under the
  # bench's 50 N push unfiltered (>= 5.6 cm filtered, >= 6.4 cm nominal); over all 218 push-task episodes of
  # a make bench run (7c39cc8: every policy, filter off / on / sidecar / one-step, every perturbation, and
  # the blend lab) link 6 >= 3.15 cm (ACT unfiltered under the push), >= 3.57 cm filtered, link 5 >= 4.07 cm,
  # while link 7 came within 3.2 mm (python -m sim.clearance RUN_DIR). Measured on the plant, not proved.
  table:
    height: 0.0
    margin: 0.0
    points:
      - {name: flange_a, frame: lbr_iiwa_link_7, offset: [0.0551, 0.0550, 0.0481]}
      - {name: flange_b, frame: lbr_iiwa_link_7, offset: [-0.0551, 0.0550, 0.0481]}
      - {name: flange_c, frame: lbr_iiwa_link_7, offset: [-0.0551, -0.0547, 0.0481]}
      - {name: flange_d, frame: lbr_iiwa_link_7, offset: [0.0551, -0.0547, 0.0481]}
  # The workspace box (model.workspace): the env's WORKSPACE (sim/envs/arm_push.py, base frame) on the tool point,
  # 1 cm inside it, by its exact coordinates like the table's height (z from below: the table above). S keeps
  # the table's level (the box's rows, with their computed margins, do not bind). Under the bench's 50 N push on
  # link 7 (adversarial, biased, noisy policies, seeds 0-1, filtered) the tool left the box for 92-110 steps
  # per episode without it (to y = 0.52 m), 0 with it (y <= 0.42 m); the expert push is unchanged (python -m
  # sim.pushbench --policy push_expert --episodes 10: filtered 10/10, certified 100 %, changed 0.5 %; CPU per
  # step p50/p99 379/669 us with each point's position computed once per state for all of its bounds, 714 us
  # p99 before). Invariance (python -m filter.cli invariance configs/arm_push.yaml --random-plants 0 --starts 60
  # --steps 200, seeds 0 and 1): 0 violations of the box, the rows or the exact bounds, 0 certificates lost;
  # most box draws now start with the tool outside the workspace (55 and 58 certified starts of 1200 draws).
  workspace:
    margin: 0.01
    lower: [0.25, -0.45, null]
    upper: [0.85, 0.45, 0.6]
    points:
      - {name: tool, frame: lbr_iiwa_link_7, offset: [0.0, 0.0, 0.045]}
x_goal: [0.0, 0.8398, 0.0, -1.6353, 0.0, 0.6665, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
# The LQR in acceleration coordinates, Bryson's rule: 1 rad, 1 rad/s and 5 rad/s^2 acceptable deviation per
# joint (a soft law, ~0.5 s time constant, so that its rollouts from anywhere along the push verify).
Q: {bryson: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]}
R: {bryson: [5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0]}
# The torque commands' metric (N*m)^-2, Bryson's rule with 10 % of each torque limit: the deviation test
# ||tau_pi - tau_lqr||_W (exact, at the measured state) and, as M(q*)^T W M(q*), the projection's metric.
weight: {bryson: [32.0, 32.0, 17.6, 17.6, 11.0, 4.0, 4.0]}
input_limits:                     # iiwa 14 joint torque limits, N*m
  lower: [-320.0, -320.0, -176.0, -176.0, -110.0, -40.0, -40.0]
  upper: [320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0]
# URDF joint position limits (rad), and rate limits with room for one control period of the bench's push (50 N,
# horizontal, random direction, at link 7's centre of mass), which the observer (model.observer) sees a period
# late, when it starts and again when it ends (the estimate then cancels a force that is gone). That period
# changes the rates by dt M(q)^-1 J(q)^T F (python -m sim.push_kick: the worst direction's |dqd| per joint, at q*
# and the largest over 16235 sampled configurations with the tool in the workspace): [0.03, 0.02, 0.20, 0.11,
# 0.99, 2.20, 0.67] and [0.13, 0.05, 0.31, 0.26, 1.50, 2.43, 0.79] rad/s, against the plant's limits [1.48, 1.48,
# 1.75, 1.31, 2.27, 2.36, 2.36]. Joints 1-4 keep 80 % of theirs (room 0.30, 0.30, 0.35, 0.26 rad/s >= the kicks);
# joint 7 takes its limit minus the kick, 2.36 - 0.79 = 1.57 (80 %, 1.888, left 0.47). Joints 5 and 6 keep 80 %
# (room 0.45, 0.47), less than their kicks: 0.77 rad/s on joint 5 (limit - kick) made the filter change 12.5 % of
# the expert's nominal commands (python -m sim.pushbench --policy push_expert --episodes 10; 0.5 % at 80 %), and
# on joint 6 the kick is 93 % of the limit at q* (103 % at worst): the 0.12 rad/s it leaves took the filtered
# expert from 10/10 to 0/10 successes (changed 98.7 %, the level 11.6 -> 0.67, binding q6_dot). So a push can
# still take joint 6 past its limit in the period it starts whenever the joint moves at more than ~0.16 rad/s
# along the push. Its end is guarded: the first predicted state must meet these limits with and without the
# observer's estimate (PredictiveFilter.release). safety-bench run --sims arm_push --perturbations push, seeds
# 0-1, filtered episodes with a violation: 5 (80 % on joint 7) -> 4 (this joint 7) -> 1 of 14 with the guard
# (the expert at a push's start), 14 of 14 unfiltered. The expert's nominal pushes reach at most 56 % of the
# plant's limits (joint 7, 1.31 rad/s).
state_limits:
  lower: [-2.96705972839, -2.09439510239, -2.96705972839, -2.09439510239, -2.96705972839, -2.09439510239,
          -3.05432619099, -1.184, -1.184, -1.400, -1.048, -1.816, -1.888, -1.570]
  upper: [2.96705972839, 2.09439510239, 2.96705972839, 2.09439510239, 2.96705972839, 2.09439510239,
          3.05432619099, 1.184, 1.184, 1.400, 1.048, 1.816, 1.888, 1.570]
barrier:
  gamma: 0.05                     # h(x+) >= (1 - gamma) h(x): h may shrink 5 % per step (time constant ~80 ms)
  margin: 0.95                    # fraction of the largest admissible level
  robustness: 0.005               # delta: h(x+) >= (1 - gamma) h(x) + delta c, a band for one-step model error
  # predictive filter: 25 planned inputs, each after the first held 16 periods (the plan spans 1.6 s). Chosen
  # from measurement: along 4 unfiltered expert pushes (480 states, 40 % in S, V/c up to 13.5) saturated
  # LQR's rollout verifies from 50 % / 70 % / 100 % of the states with hold 4 / 8 / 16.
  horizon: 25
  hold: 16
  # the planning QP constrains each held input's last state only (25 of 385 per plan; every plan is verified on
  # all 385): a block's velocities are linear in time on the arm's double integrator, so its ends bound them.
  # 8x cheaper QP solves at the same verified fraction (the expert under latency, seed 0: p50 293 -> 35 ms,
  # 42/46 vs 41/43 plans verified; the arm's own QP 2.2x: 403 -> 180 ms); the tight cart-pole keeps every
  # period, as its softened QP plans steer its recovery (unsafe steps 166 -> 178 over 5 pushed episodes)
  qp_every_period: false
  predictive_inside: true         # it decides inside S too: the push leaves S (V/c up to ~13) and comes back
  # plans keep every state 0.1 % of its half-range inside its limits (2.1e-3 rad on the shoulder and elbow
  # joints, ~1e-3 rad/s, 0.2 mm on the table): room for the model's one-period error on the plant. With 0 a
  # filtered Diffusion push braked joint 4 onto its URDF limit and PyBullet ended 8.3e-6 rad beyond it (the
  # from-empty bench at dfcb956: 2 of 12 filtered Diffusion episodes, joint_position for one step)
  tightening: 0.001
fallback:
  threshold: 3.0                  # ||tau_pi - tau_lqr||_W (weight above): e.g. 30 % of one joint's torque limit
  hysteresis: 10                  # steps (about 42 ms)
