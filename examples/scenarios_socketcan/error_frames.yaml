# Error frames on both buses mid-move. SocketCAN only: an error frame is not data,
# and neither the simulated buses nor udp_multicast carry one. python-can sockets
# receive them (it sets the error mask); every node counts each as "not a standard
# data frame" (rejected_by_reason in the record) and goes on: nothing moves, stops
# or freezes, so the run is the one without them, number for number.
name: error frames
description: 20 controller-problem error frames on vcan0, then 20 on vcan1, mid-move
setup: {interface: socketcan}
scenario:
  initial_q2_deg: [0, 30, 0, -60, 0, 45, 0]
  duration_s: 0.5
  moves:
    - {kind: quintic, axes: [1, 2, 3, 4, 5, 6, 7],
       target_deg: [5, 35, 5, -55, 5, 50, 5], start_s: 0.05, duration_s: 0.35}
faults:
  - {at_cycle: 150, error_frames: robot, count: 20}
  - {at_cycle: 200, error_frames: plant, count: 20}
expect:
  run_completes: true
  emcy: none
  final_state: {joints: OPERATIONAL}
  controller_blames: nothing
  max_tracking_error_rad: 0.05
  max_motor_torque_nm: 200
