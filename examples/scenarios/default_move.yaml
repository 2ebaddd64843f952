# The shipped default move, shortened: every axis moves by a quintic and holds.
name: default move
description: every axis moves, tracks and settles in lockstep (bit for bit the single-process loop)
scenario:
  initial_q2_deg: [0, 30, 0, -60, 0, 45, 0]
  duration_s: 2.5
  moves:
    - {kind: quintic, axes: [1, 2, 3, 4, 5, 6, 7],
       target_deg: [30, 50, 30, -35, 40, 15, 45], start_s: 0.2, duration_s: 1.5}
expect:
  max_tracking_error_rad: 0.06
  settling_time_s: 1.8
  overshoot_percent: 2.0
  steady_state_error_rad: 2.0e-3
  max_motor_torque_nm: 200
  emcy: none
  final_state: {joints: OPERATIONAL}
  controller_blames: nothing
  run_completes: true
