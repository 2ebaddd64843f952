# A joint DSP stopped for 50 ms (SIGSTOP, then SIGCONT): to the robot controller it is
# as good as gone; the others hold, the plant brakes its axis.
name: joint 4 hung
scenario:
  initial_q2_deg: [0, 30, 0, -60, 0, 45, 0]
  duration_s: 0.3
  moves:
    - {kind: quintic, axes: [1, 2, 3, 4, 5, 6, 7],
       target_deg: [2, 32, 2, -58, 2, 47, 2], start_s: 0.02, duration_s: 0.2}
faults:
  - {at_cycle: 80, stall: joint-4, duration_s: 0.05}
expect:
  controller_blames: joint-4
  final_state: {joints: HOLD}
  run_completes: false
  emcy: [{node: robot-controller, code: COMMUNICATION_TIMEOUT},
         {node: plant, code: COMMUNICATION_TIMEOUT}]
