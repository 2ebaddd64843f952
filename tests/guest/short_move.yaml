# The socketcan guest scenario: every axis makes a small quintic move, then holds.
# Short, because the QEMU guest is ~100x slower than the host (README: the QEMU guest).
initial_q2_deg: [0.0, 30.0, 0.0, -60.0, 0.0, 45.0, 0.0]
moves:
  - kind: quintic
    axes: [1, 2, 3, 4, 5, 6, 7]
    target_deg: [3.0, 33.0, 3.0, -57.0, 4.0, 42.0, 5.0]
    start_s: 0.02
    duration_s: 0.2
duration_s: 0.35
variant: fixed
