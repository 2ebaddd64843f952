# The plant bus falls silent: no SENSORS, the joints brake.
name: plant bus silent
scenario:
  initial_q2_deg: [0, 30, 0, -60, 0, 45, 0]
  duration_s: 0.3
  moves:
    - {kind: quintic, axes: [1, 2, 3, 4, 5, 6, 7],
       target_deg: [2, 32, 2, -58, 2, 47, 2], start_s: 0.02, duration_s: 0.2}
faults:
  - {at_cycle: 80, silence: plant}
expect:
  final_state: {joints: BRAKED}
  controller_blames: no joint answered
  run_completes: false
  emcy: [{node: joints, code: COMMUNICATION_TIMEOUT},
         {node: plant, code: COMMUNICATION_TIMEOUT},
         {node: robot-controller, code: COMMUNICATION_TIMEOUT}]
