# One COMMAND with bit 24 of axis 1's set-point flipped (1 rad): the joint refuses the jump
# and keeps closing in on its last accepted set-point.
name: set-point corrupted
scenario:
  initial_q2_deg: [0, 30, 0, -60, 0, 45, 0]
  duration_s: 0.3
  moves:
    - {kind: quintic, axes: [1, 2, 3, 4, 5, 6, 7],
       target_deg: [2, 32, 2, -58, 2, 47, 2], start_s: 0.02, duration_s: 0.2}
faults:
  - {at_cycle: 80, corrupt: [0x200], byte: 7, xor: 0x01}
expect:
  run_completes: true
  max_deviation_rad: 1.0e-4
  emcy: [{node: joint-1, code: SETPOINT_JUMP}]
