# One cycle's COMMAND lost: the joints run that cycle on the last set-point, late.
name: COMMAND lost
scenario:
  initial_q2_deg: [0, 30, 0, -60, 0, 45, 0]
  duration_s: 0.3
  moves:
    - {kind: quintic, axes: [1, 2, 3, 4, 5, 6, 7],
       target_deg: [2, 32, 2, -58, 2, 47, 2], start_s: 0.02, duration_s: 0.2}
faults:
  - {at_cycle: 80, drop: [0x200]}
expect:
  run_completes: true
  max_deviation_rad: 1.0e-4
  success_rate: 0.99
  emcy: none
