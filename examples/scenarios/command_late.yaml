# One cycle's COMMAND 0.6 ms late (after the joints' 0.4 ms grace): run on the last set-point.
name: COMMAND late
scenario:
  initial_q2_deg: [0, 30, 0, -60, 0, 45, 0]
  duration_s: 0.3
  moves:
    - {kind: quintic, axes: [1, 2, 3, 4, 5, 6, 7],
       target_deg: [2, 32, 2, -58, 2, 47, 2], start_s: 0.02, duration_s: 0.2}
faults:
  - {at_cycle: 80, delay: [0x200], by_ms: 0.6}
expect:
  run_completes: true
  max_deviation_rad: 1.0e-4
  emcy: none
