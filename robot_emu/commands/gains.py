"""`robot-emu gains`: design and check joint gains on the per-joint linear model.

Pole placement (or the robust design over the inertia range) on the
fourth-order joint model (J, k, d, m_ii) sampled like the kernel; prints the
gains, the closed-loop poles over the inertia range and the margins of (24),
(27) and (36).  With --write, stores a gains file for `simulate --gains`.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

from joint_dsp.errors import GainValidationError
from joint_dsp.gains import (design_pd, design_robust_state_feedback, design_state_feedback,
                             pole_table, validate_gains)
from robot_controller.arm_check import checked_whole_arm
from robot_controller.central import joint_plant_linear
from robot_emu.commands import HelpFormatter
from robot_emu.config import PERIOD_S, ConfigError, GainsFile, floats_argument, load_model

DESIGNS = ("robust", "robust-passive", "placement", "passive", "pd")
# Default bandwidth per axis of the shipped lwr7 (docs/gains.md says why).
DEFAULT_BANDWIDTH_HZ = (3.0, 4.0, 4.0, 4.0, 10.0, 10.0, 10.0)
DEFAULT_DESIGN = "robust"


def design_axis(model, axis: int, design: str, bandwidth_hz: float, inertia_kgm2=None):
    """Gains of one axis (0-based) by the named design.

    The robust designs cover the inertia range the axis meets in the arm
    (``coupled_inertia_range``), not only its own m_ii: the other links, held by
    springs, let it see less (axis 4 of the lwr7: 0.13 against m_44 >= 1.4 kg m^2),
    and gains robust only over m_ii made the coupled arm unstable.
    """
    if design in ("robust", "robust-passive"):
        plant = joint_plant_linear(model, axis, model.coupled_inertia_range(axis))
        return design_robust_state_feedback(plant, bandwidth_hz,
                                            keep_passivity=design == "robust-passive").gains
    plant = joint_plant_linear(model, axis)
    if design == "pd":
        return design_pd(plant, bandwidth_hz, inertia_kgm2)
    return design_state_feedback(plant, bandwidth_hz, inertia_kgm2,
                                 keep_passivity=design == "passive")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "gains", help="design joint gains and report the stability margins",
        description="Design the four gains (K_P, K_D, K_T, K_S) of one or all axes for a "
                    "closed-loop bandwidth (-3 dB of the sampled q2/q2d loop), print the "
                    "closed-loop poles over the axis's inertia range m_ii(q) and the margins of "
                    "conditions (24), (27), (36) of Albu-Schaeffer & Hirzinger 2001.",
        formatter_class=HelpFormatter)
    which = p.add_mutually_exclusive_group()
    which.add_argument("--axis", type=int, default=2, help="axis number 1..7")
    which.add_argument("--all", action="store_true", help="every axis")
    p.add_argument("--design", choices=DESIGNS, default=DEFAULT_DESIGN,
                   help="robust: max-min damping over the inertia range (fixed gains); "
                        "placement: poles placed at --inertia-kgm2; passive / robust-passive: "
                        "K_S = K_T d / k so (36) holds; pd: K_T = K_S = 0")
    p.add_argument("--bandwidth-hz", metavar="HZ[,HZ...]",
                   help="one value, or one per axis with --all (default: the lwr7 defaults "
                        + ", ".join(f"{b:g}" for b in DEFAULT_BANDWIDTH_HZ) + ")")
    p.add_argument("--inertia-kgm2", type=float,
                   help="link inertia for placement/passive/pd (default: the axis's maximum)")
    p.add_argument("--strict-passivity", action="store_true",
                   help="also refuse gains that break (36)")
    p.add_argument("--write", metavar="GAINS.yaml", help="write a gains file (needs --all)")
    p.add_argument("--urdf", help="robot URDF (with --drives) instead of the shipped lwr7")
    p.add_argument("--drives", help="drive-parameter YAML for --urdf")
    p.set_defaults(run=run)


def run(args) -> int:
    model = load_model(args.urdf, args.drives)
    n = model.n_joints
    if args.write and not args.all:
        raise ConfigError("--write stores all axes: add --all")
    axes = list(range(n)) if args.all else [args.axis - 1]
    if not all(0 <= a < n for a in axes):
        raise ConfigError(f"--axis {args.axis}: axes are numbered 1..{n}")
    if args.bandwidth_hz:
        bws = floats_argument(args.bandwidth_hz, "--bandwidth-hz", len(axes))
    elif n == len(DEFAULT_BANDWIDTH_HZ):
        bws = [DEFAULT_BANDWIDTH_HZ[a] for a in axes]
    else:
        raise ConfigError(f"no default bandwidths for a {n}-axis robot: give --bandwidth-hz")
    nyquist_hz = 0.5 / PERIOD_S
    if not all(0 < bw < nyquist_hz for bw in bws):
        raise ConfigError(f"--bandwidth-hz {args.bandwidth_hz}: every bandwidth must be > 0 Hz "
                          f"and below {nyquist_hz:g} Hz (the Nyquist frequency of the "
                          f"{PERIOD_S * 1e3:g} ms loop)")
    if args.inertia_kgm2 is not None and not (math.isfinite(args.inertia_kgm2)
                                              and args.inertia_kgm2 > 0):
        raise ConfigError(f"--inertia-kgm2 {args.inertia_kgm2}: must be a finite link inertia "
                          "> 0 kg m^2")
    designed, refused = [], []
    for axis, bw in zip(axes, bws):
        plant = joint_plant_linear(model, axis)
        print(f"axis {axis + 1} ({model.joint_names[axis]}): {args.design} design at {bw:g} Hz; "
              f"J = {plant.motor_inertia_kgm2:g} kg m^2, k = {plant.stiffness_nm_per_rad:g} N m/rad, "
              f"d = {plant.damping_nms_per_rad:g} N m s/rad, f_v = "
              f"{plant.viscous_friction_nms_per_rad:g} N m s/rad, m_ii in "
              f"[{plant.link_inertia_min_kgm2:.4g}, {plant.link_inertia_max_kgm2:.4g}] kg m^2 "
              f"(in the arm: from {model.coupled_inertia_range(axis)[0]:.4g}), "
              f"alpha = {plant.gravity_gradient_bound_nm_per_rad:.4g} N m/rad", file=sys.stderr)
        g = design_axis(model, axis, args.design, bw, args.inertia_kgm2)
        print(f"  K_P = {g.kp_nm_per_rad:.6g} N m/rad   K_D = {g.kd_nms_per_rad:.6g} N m s/rad   "
              f"K_T = {g.kt_nm_per_rad:.6g} N m/rad   K_S = {g.ks_nms_per_rad:.6g} N m s/rad")
        print("  " + pole_table(plant, g).replace("\n", "\n  "))
        try:
            report = validate_gains(plant, g, strict_passivity=args.strict_passivity)
            print("  " + report.format().replace("\n", "\n  "))
        except GainValidationError as exc:
            print(f"  REFUSED: {exc}")
            refused.append(axis + 1)
        designed.append(g)
        print()
    if args.all:
        # the axes together: the link inertia's off-diagonal terms couple them
        arm = checked_whole_arm(model, designed)
        print(arm.format())
        print()
    if refused:
        raise ConfigError(f"gains of axes {refused} were refused (see above); nothing written")
    if args.all and not arm.stable:
        raise ConfigError(f"the gains are {arm.instability()}; nothing written")
    if args.write:
        header = (f"# Joint gains of {model.name}, written by:\n#   robot-emu gains --all "
                  f"--design {args.design} --bandwidth-hz {','.join(f'{b:g}' for b in bws)} "
                  f"--write {args.write}\n")
        text = GainsFile(tuple(designed), tuple(bws), args.design).to_yaml(model, header)
        Path(args.write).write_text(text)
        print(f"wrote {args.write}")
    return 0
