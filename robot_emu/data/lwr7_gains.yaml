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
  kp_nm_per_rad: 29767.03573025836
  kd_nms_per_rad: 2262.1845581354323
  kt_nm_per_rad: 181016.5377747688
  ks_nms_per_rad: 429.9853447964537
- name: a2
  bandwidth_hz: 4.0
  kp_nm_per_rad: 96903.26985815793
  kd_nms_per_rad: 4786.745482709627
  kt_nm_per_rad: 299836.7936195396
  ks_nms_per_rad: -3099.3654102070914
- name: a3
  bandwidth_hz: 4.0
  kp_nm_per_rad: 20887.637853772463
  kd_nms_per_rad: 1579.2249662108404
  kt_nm_per_rad: 70846.73817663007
  ks_nms_per_rad: 318.3499502371176
- name: a4
  bandwidth_hz: 4.0
  kp_nm_per_rad: 4226.562015048861
  kd_nms_per_rad: 286.85144117981184
  kt_nm_per_rad: 21421.39308273576
  ks_nms_per_rad: 352.8123045660955
- name: a5
  bandwidth_hz: 10.0
  kp_nm_per_rad: 18731.707360013326
  kd_nms_per_rad: 552.4640950571968
  kt_nm_per_rad: 45751.345642021515
  ks_nms_per_rad: 65.1852917820055
- name: a6
  bandwidth_hz: 10.0
  kp_nm_per_rad: 5864.476827728089
  kd_nms_per_rad: 182.1831473655526
  kt_nm_per_rad: 22819.136114444133
  ks_nms_per_rad: 133.41863408602183
- name: a7
  bandwidth_hz: 10.0
  kp_nm_per_rad: 24559.851179683956
  kd_nms_per_rad: 433.0189826208107
  kt_nm_per_rad: -2720.7000186916457
  ks_nms_per_rad: 178.84545269817772
