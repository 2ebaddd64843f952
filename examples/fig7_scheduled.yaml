# Fig. 7 (Albu-Schaeffer & Hirzinger 2001): axis 1 steps while axis 2 moves from 90 to
# 0 deg and m11 falls from 10.3 to 0.1 kg m^2; axis 1's gains scheduled on m11 and
# uploaded by the robot controller ahead of the cycle each one is for.
# Written by: python tools/make_fig7_scenario.py
initial_q2_deg: [0.0, 90.0, 0.0, 0.0, 0.0, 0.0, 0.0]
moves:
- kind: quintic
  axes: [1]
  target_deg: [0.2864788975654116]
  start_s: 0.25
  duration_s: 0.01
- kind: quintic
  axes: [2]
  target_deg: [0.0]
  start_s: 0.5
  duration_s: 3.0
- kind: quintic
  axes: [1]
  target_deg: [0.0]
  start_s: 1.25
  duration_s: 0.01
- kind: quintic
  axes: [1]
  target_deg: [0.2864788975654116]
  start_s: 2.25
  duration_s: 0.01
- kind: quintic
  axes: [1]
  target_deg: [0.0]
  start_s: 3.25
  duration_s: 0.01
- kind: quintic
  axes: [1]
  target_deg: [0.2864788975654116]
  start_s: 4.25
  duration_s: 0.01
- kind: quintic
  axes: [1]
  target_deg: [0.0]
  start_s: 5.25
  duration_s: 0.01
duration_s: 6.25
variant: float
friction: false
friction_compensation: false
feedforward: false
gain_schedules:
- axis: 1
  edges_kgm2: [0.1, 0.21651446986440145, 0.468785156606628, 1.0149876966298446, 2.1975952305470074, 4.7581116631842235,
    10.302000243099574]
  gains:
  - {kp_nm_per_rad: 17418.289761836608, kd_nms_per_rad: 529.2702253865729, kt_nm_per_rad: -12600.000238141723,
    ks_nms_per_rad: 1049.4830177664785}
  - {kp_nm_per_rad: 5739.401797359665, kd_nms_per_rad: 215.31011378671127, kt_nm_per_rad: -3011.4092594892227,
    ks_nms_per_rad: 1016.8577971761431}
  - {kp_nm_per_rad: 18581.499249735774, kd_nms_per_rad: 782.8631994389001, kt_nm_per_rad: 118242.46298914871,
    ks_nms_per_rad: 398.2376836492225}
  - {kp_nm_per_rad: 26265.266855728325, kd_nms_per_rad: 1370.580457571609, kt_nm_per_rad: 143821.51454624734,
    ks_nms_per_rad: -197.3051387492244}
  - {kp_nm_per_rad: 36261.85771932552, kd_nms_per_rad: 2349.4021904197857, kt_nm_per_rad: 135994.4291882072,
    ks_nms_per_rad: -1191.1205070065291}
  - {kp_nm_per_rad: 51027.36784849097, kd_nms_per_rad: 4092.122470897043, kt_nm_per_rad: 114000.31495154733,
    ks_nms_per_rad: -2950.316301820732}
