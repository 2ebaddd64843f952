# Drive parameters of the shipped lwr7 arm, one entry per URDF joint, in URDF order.
# Units are in the field names; all inertias/torques are seen at the link (after the gear).
#
# Axis 2 (a2) is Table 1 of Albu-Schaeffer & Hirzinger 2001 exactly:
#   J = 4.44 kg m^2, k = 1.4e4 N m/rad, d = 0.1075 N m s/rad, f_v = d1 = 41.995 N m s/rad.
# The other axes are NOT from the paper. They are scaled from axis 2 by the axis's
# torque class, like the LWR (axes 1-2 large, 3-4 medium, 5-7 small drives), with the
# class factor s = motor torque limit / 176 N m (KUKA LWR4 class limits 176 / 100 / 38 N m):
#   J, k, d, d1, tau_C  scale with s   (large s = 1, medium s = 0.5682, small s = 0.2159)
#   mu = 0.015 for every axis (torque-dependent Coulomb part, harmonic-drive-like)
#   tau_C = 2.0 N m for the large class: assumed, Table 1 gives no Coulomb value.
# Scaling J and k together keeps sqrt(k/J) = 56 rad/s on every axis; with the arm's
# link inertias the fastest coupled joint mode is 137 Hz (< 150 Hz budget), see
# RobotModel.fastest_joint_mode_rad_per_s().
# Sensors: motor encoder 8192 counts per motor rev x gear 160 -> 8192*160/(2 pi) = 208608.6
# counts per link rad; link encoder 18 bit absolute -> 2^18/(2 pi) = 41721.5 counts/rad;
# torque sensor LSB 0.01 / 0.005 / 0.002 N m for the large / medium / small class.
# Position limits: LWR4 values, +-170 deg on roll axes, +-120 deg on pitch axes.
# Peak velocities: LWR4+ values, 110/110/128/128/204/184/184 deg/s; the joint DSP refuses a
# set-point that moves further in one cycle than its axis's peak velocity allows.
robot: lwr7
joints:
  - name: a1
    motor_inertia_kgm2: 4.44
    stiffness_nm_per_rad: 14000.0
    damping_nms_per_rad: 0.1075
    viscous_friction_nms_per_rad: 41.995
    coulomb_friction_nm: 2.0
    torque_dependent_friction: 0.015
    motor_torque_limit_nm: 176.0
    position_limits_rad: [-2.967060, 2.967060]
    motor_encoder_counts_per_rad: 208608.6
    link_encoder_counts_per_rad: 41721.5
    torque_sensor_lsb_nm: 0.01
    max_velocity_rad_per_s: 1.919862   # 110 deg/s
  - name: a2
    motor_inertia_kgm2: 4.44
    stiffness_nm_per_rad: 14000.0
    damping_nms_per_rad: 0.1075
    viscous_friction_nms_per_rad: 41.995
    coulomb_friction_nm: 2.0
    torque_dependent_friction: 0.015
    motor_torque_limit_nm: 176.0
    position_limits_rad: [-2.094395, 2.094395]
    motor_encoder_counts_per_rad: 208608.6
    link_encoder_counts_per_rad: 41721.5
    torque_sensor_lsb_nm: 0.01
    max_velocity_rad_per_s: 1.919862   # 110 deg/s
  - name: a3
    motor_inertia_kgm2: 2.523
    stiffness_nm_per_rad: 7955.0
    damping_nms_per_rad: 0.06108
    viscous_friction_nms_per_rad: 23.861
    coulomb_friction_nm: 1.136
    torque_dependent_friction: 0.015
    motor_torque_limit_nm: 100.0
    position_limits_rad: [-2.967060, 2.967060]
    motor_encoder_counts_per_rad: 208608.6
    link_encoder_counts_per_rad: 41721.5
    torque_sensor_lsb_nm: 0.005
    max_velocity_rad_per_s: 2.234021   # 128 deg/s
  - name: a4
    motor_inertia_kgm2: 2.523
    stiffness_nm_per_rad: 7955.0
    damping_nms_per_rad: 0.06108
    viscous_friction_nms_per_rad: 23.861
    coulomb_friction_nm: 1.136
    torque_dependent_friction: 0.015
    motor_torque_limit_nm: 100.0
    position_limits_rad: [-2.094395, 2.094395]
    motor_encoder_counts_per_rad: 208608.6
    link_encoder_counts_per_rad: 41721.5
    torque_sensor_lsb_nm: 0.005
    max_velocity_rad_per_s: 2.234021   # 128 deg/s
  - name: a5
    motor_inertia_kgm2: 0.9586
    stiffness_nm_per_rad: 3023.0
    damping_nms_per_rad: 0.02321
    viscous_friction_nms_per_rad: 9.067
    coulomb_friction_nm: 0.4318
    torque_dependent_friction: 0.015
    motor_torque_limit_nm: 38.0
    position_limits_rad: [-2.967060, 2.967060]
    motor_encoder_counts_per_rad: 208608.6
    link_encoder_counts_per_rad: 41721.5
    torque_sensor_lsb_nm: 0.002
    max_velocity_rad_per_s: 3.560472   # 204 deg/s
  - name: a6
    motor_inertia_kgm2: 0.9586
    stiffness_nm_per_rad: 3023.0
    damping_nms_per_rad: 0.02321
    viscous_friction_nms_per_rad: 9.067
    coulomb_friction_nm: 0.4318
    torque_dependent_friction: 0.015
    motor_torque_limit_nm: 38.0
    position_limits_rad: [-2.094395, 2.094395]
    motor_encoder_counts_per_rad: 208608.6
    link_encoder_counts_per_rad: 41721.5
    torque_sensor_lsb_nm: 0.002
    max_velocity_rad_per_s: 3.211406   # 184 deg/s
  - name: a7
    motor_inertia_kgm2: 0.9586
    stiffness_nm_per_rad: 3023.0
    damping_nms_per_rad: 0.02321
    viscous_friction_nms_per_rad: 9.067
    coulomb_friction_nm: 0.4318
    torque_dependent_friction: 0.015
    motor_torque_limit_nm: 38.0
    position_limits_rad: [-2.967060, 2.967060]
    motor_encoder_counts_per_rad: 208608.6
    link_encoder_counts_per_rad: 41721.5
    torque_sensor_lsb_nm: 0.002
    max_velocity_rad_per_s: 3.211406   # 184 deg/s
