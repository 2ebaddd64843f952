# Joint gains of lwr7, written by:
#   robot-emu gains --all --design robust --bandwidth-hz 3,4,4,4,10,10,10 --write robot_emu/data/lwr7_gains.yaml
version: 1
robot: lwr7
design: robust
period_s: 0.001
derivative_filter_s: 0.0005
axes:
- name: a1
  bandwidth_hz: 3.0
  kp_nm_per_rad: 12158.32910521324
  kd_nms_per_rad: 867.4173220202929
  kt_nm_per_rad: 72416.73086849993
  ks_nms_per_rad: 725.314127428415
- name: a2
  bandwidth_hz: 4.0
  kp_nm_per_rad: 5401.114679009903
  kd_nms_per_rad: 352.35144062674647
  kt_nm_per_rad: 5124.4938072330215
  ks_nms_per_rad: 303.9907487842432
- name: a3
  bandwidth_hz: 4.0
  kp_nm_per_rad: 9548.32186477958
  kd_nms_per_rad: 600.0226762107409
  kt_nm_per_rad: 61846.4373652001
  ks_nms_per_rad: 393.06358261127644
- name: a4
  bandwidth_hz: 4.0
  kp_nm_per_rad: 24312.298669266722
  kd_nms_per_rad: 1497.4053239996379
  kt_nm_per_rad: 74863.14306027819
  ks_nms_per_rad: -838.9220970516944
- name: a5
  bandwidth_hz: 10.0
  kp_nm_per_rad: 6912.69873718626
  kd_nms_per_rad: 215.3369790090721
  kt_nm_per_rad: 26466.35154671248
  ks_nms_per_rad: 124.54340803438349
- name: a6
  bandwidth_hz: 10.0
  kp_nm_per_rad: 3784.469822630466
  kd_nms_per_rad: 113.7172964372865
  kt_nm_per_rad: 9599.649706742535
  ks_nms_per_rad: 88.66712789047541
- name: a7
  bandwidth_hz: 10.0
  kp_nm_per_rad: 14137.644446222053
  kd_nms_per_rad: 265.2460099469435
  kt_nm_per_rad: -2720.700075721813
  ks_nms_per_rad: 132.53289705487614
