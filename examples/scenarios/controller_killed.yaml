# The bus master dies: the joints hold, the plant brakes every axis.
name: robot controller killed
scenario:
  initial_q2_deg: [0, 30, 0, -60, 0, 45, 0]
  duration_s: 0.3
  moves:
    - {kind: quintic, axes: [1, 2, 3, 4, 5, 6, 7],
       target_deg: [2, 32, 2, -58, 2, 47, 2], start_s: 0.02, duration_s: 0.2}
faults:
  - {at_cycle: 80, kill: robot-controller}
expect:
  final_state: {joints: HOLD}
  run_completes: false
  emcy: [{node: joints, code: COMMUNICATION_TIMEOUT},
         {node: plant, code: COMMUNICATION_TIMEOUT}]
