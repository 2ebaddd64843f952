# A joint DSP's process dies mid-move (docs/protocol.md, safe states): the robot
# controller notices the missing STATUS, names the joint and stops the run; the
# other joints hold, the plant brakes the lost axis.
name: joint 4 killed
scenario:
  initial_q2_deg: [0, 30, 0, -60, 0, 45, 0]
  duration_s: 0.3
  moves:
    - {kind: quintic, axes: [1, 2, 3, 4, 5, 6, 7],
       target_deg: [2, 32, 2, -58, 2, 47, 2], start_s: 0.02, duration_s: 0.2}
faults:
  - {at_cycle: 80, kill: joint-4}
expect:
  controller_blames: joint-4
  final_state: {joints: HOLD, joint-4: OPERATIONAL}
  emcy: [{node: robot-controller, code: COMMUNICATION_TIMEOUT},
         {node: plant, code: COMMUNICATION_TIMEOUT}]
  run_completes: false
