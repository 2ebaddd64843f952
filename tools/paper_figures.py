#!/usr/bin/env python3
"""Regenerate the analogues of Figs. 5 and 7 of Albu-Schaeffer & Hirzinger (2001).

- fig5_pd_vs_state_feedback.png: axis 2 at m22 max (arm stretched, q2 = 30 deg,
  q3 = 90 deg so axis 2 is inertially decoupled), a 0.002 rad step: four-gain state feedback at 8 Hz, PD at the same bandwidth
  (oscillates) and the best-damped PD (about half the bandwidth, Fig. 6 text);
  nonlinear 7-axis simulation solid, linear discrete analysis dashed; motor
  torque below.
- fig7_fixed_vs_scheduled.png: axis 1 square-wave steps of 0.005 rad every
  1 s while axis 2 moves (quintic) from 90 to 0 deg in 3 s: fixed (default)
  gains versus gains scheduled on m11; m11(t) and the axis-2 angle below.

The scenarios and numbers are those of tests/test_paper.py.

    python tools/paper_figures.py [--out DIR]      (default docs/figures/)
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from joint_dsp.gains import (JointPlantLinear, bandwidth_hz, design_pd,  # noqa: E402
                             design_state_feedback, overshoot_fraction, step_response,
                             worst_damping_ratio)
from plant import FlexibleJointPlant, SensorModel  # noqa: E402
from robot_controller.central import joint_plant_linear  # noqa: E402
from robot_emu.closed_loop import ClosedLoop  # noqa: E402
from robot_emu.commands.gains import DEFAULT_BANDWIDTH_HZ  # noqa: E402
from robot_emu.paper import (AXIS1, AXIS1_STEP_PERIOD_S, AXIS2, AXIS1_STEP_RAD, FIG5_BANDWIDTH_HZ,  # noqa: E402
                             FIG5_STEP_AT_S as STEP_AT_S, FIG5_STEP_RAD as STEP_RAD,
                             FIG5_DURATION_S, FIG7_DURATION_S, FIG7_MOVE_S, Q_M22_MAX, SCHEDULE_CAP_HZ,
                             axis1_steps, fig5_trajectory, fig7_schedule,
                             fig7_trajectory,
                             rise_time_s)
from robot_model import RobotModel  # noqa: E402

from robot_bus.frames import CYCLE_PERIOD_S as PERIOD_S  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def designed_gains(model: RobotModel):
    from joint_dsp.gains import design_robust_state_feedback
    return [design_robust_state_feedback(joint_plant_linear(model, a), bw).gains
            for a, bw in enumerate(DEFAULT_BANDWIDTH_HZ[:model.n_joints])]


def default_gains(model: RobotModel, path: str | None = None, designed: bool = False):
    """Gains of all axes: a gains file (shipped default if path is None) or designed here."""
    if designed:
        return designed_gains(model), f"designed here: robust state feedback, bw {DEFAULT_BANDWIDTH_HZ} Hz"
    from robot_emu.config import load_gains
    try:
        return list(load_gains(path, model).gains), path or "shipped default robot_emu/data/lwr7_gains.yaml"
    except (FileNotFoundError, OSError):
        if path is not None:
            raise
        return designed_gains(model), (f"designed here: robust state feedback, bw {DEFAULT_BANDWIDTH_HZ} Hz "
                                       "(shipped gains file missing)")


def check_other_axes(trace, studied, what: str, limit_rad: float = 1e-3) -> None:
    """Warn when an axis that only regulates drifts off its set-point (coupled instability)."""
    err = np.max(np.abs(trace["q2_rad"] - trace["q2d_rad"]), axis=0)
    studied = (studied,) if isinstance(studied, int) else tuple(studied)
    others = [a for a in range(err.size) if a not in studied and err[a] > limit_rad]
    if others:
        print(f"  WARNING {what}: axes that only hold their set-point drift off it: "
              + ", ".join(f"axis {a + 1} {err[a] * 1e3:.1f} mrad" for a in others)
              + " max |q2d - q2| (coupling or instability through the other axes)")


def frictionless(plant: JointPlantLinear) -> JointPlantLinear:
    return JointPlantLinear(**{**plant.__dict__, "viscous_friction_nms_per_rad": 0.0})


def run(model, gains, trajectory, duration_s, *, schedules=None):
    """The tests' nonlinear run: no friction, unquantized sensors, float kernel."""
    plant = FlexibleJointPlant(model, friction=False, sensor_model=SensorModel(model, quantize=False))
    plant.reset(trajectory.sample(0.0))
    loop = ClosedLoop(model, plant, gains, trajectory, variant="float", schedules=schedules)
    return loop.run(duration_s)


def save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------ Fig. 5

def fig5(model, default, out: Path) -> Path:
    m22 = model.mass_matrix(Q_M22_MAX)[AXIS2, AXIS2]
    gamma = model.gravity_jacobian(Q_M22_MAX)[AXIS2, AXIS2]
    linear = frictionless(joint_plant_linear(model, AXIS2, (m22, m22)))
    sf = design_state_feedback(linear, FIG5_BANDWIDTH_HZ, m22)
    pd_same = design_pd(linear, FIG5_BANDWIDTH_HZ, m22)
    traj = fig5_trajectory()
    k0 = int(round(STEP_AT_S / PERIOD_S))

    def simulate(g):
        gains = list(default)
        gains[AXIS2] = g
        tr = run(model, gains, traj, FIG5_DURATION_S)
        check_other_axes(tr, AXIS2, f"Fig. 5 run, axis-2 gains {g.as_tuple()}")
        y = (tr["q2_rad"][:, AXIS2] - Q_M22_MAX[AXIS2]) / STEP_RAD
        n_after = y.size - k0
        _, lin = step_response(linear, g, m22, duration_s=n_after * PERIOD_S, gravity_gradient=gamma)
        return tr, y, np.asarray(lin)[:n_after]

    tr_sf, y_sf, lin_sf = simulate(sf)
    sf_overshoot = overshoot_fraction(y_sf[k0:])
    sf_bw = bandwidth_hz(linear, sf, m22)
    # the fastest PD whose step overshoots no more than the state feedback's (Fig. 6 text)
    best_bw_req, best = 0.0, None
    for bw in np.arange(2.0, sf_bw, 0.25):
        g = design_pd(linear, float(bw), m22)
        _, y = step_response(linear, g, m22, duration_s=2.0)
        if overshoot_fraction(np.asarray(y)) <= sf_overshoot + 1e-3:
            best_bw_req, best = float(bw), g
    cases = [("state feedback (K_P, K_D, K_T, K_S)", sf, "C0"),
             ("PD, same bandwidth", pd_same, "C3"),
             ("PD, best damped", best, "C2")]

    fig, (ax_q, ax_t) = plt.subplots(2, 1, figsize=(10, 7.5), sharex=True,
                                     gridspec_kw={"height_ratios": [3, 2]})
    t = tr_sf.t_s
    ax_q.plot(t, np.where(t >= STEP_AT_S, STEP_RAD, 0.0) * 1e3, color="k", lw=0.8, ls=":",
              label="set-point q2d")
    print(f"Fig. 5: axis 2 at m22 max = {m22:.3f} kg m^2 (q2 = 30 deg, arm stretched), "
          f"gravity gradient {gamma:.1f} N m/rad, {STEP_RAD} rad step")
    print(f"  {'controller':<36} {'bw_Hz':>6} {'zeta_min':>8} {'overshoot_sim_%':>15} "
          f"{'overshoot_lin_%':>15} {'rise_ms':>7} {'tau_m_pp_Nm':>11}   gains kP, kD, kT, kS")
    tau_max = model.drives[AXIS2].motor_torque_limit_nm
    for i, (name, g, color) in enumerate(cases):
        tr, y, lin = (tr_sf, y_sf, lin_sf) if i == 0 else simulate(g)
        bw = bandwidth_hz(linear, g, m22)
        zeta = worst_damping_ratio(linear, g, m22)
        ov, ov_lin = overshoot_fraction(y[k0:]), overshoot_fraction(lin)
        rise = rise_time_s(t[k0:] - STEP_AT_S, y[k0:])
        tau_m = tr["tau_m_nm"][:, AXIS2]
        label = f"{name}: {bw:.1f} Hz, overshoot {ov * 100:.0f} %"
        ax_q.plot(t, y * STEP_RAD * 1e3, color=color, lw=1.6, label=label)
        ax_q.plot(t[k0:], lin * STEP_RAD * 1e3, color=color, lw=1.2, ls="--")
        ax_t.plot(t, tau_m, color=color, lw=1.2, label=name)
        n_sat = int(np.count_nonzero(tr["flags"][:, AXIS2] & 1))
        if n_sat:
            print(f"  NOTE {name}: tau_m of axis 2 saturated (+-{tau_max:g} N m) in {n_sat} of {t.size} cycles")
        print(f"  {name:<36} {bw:>6.2f} {zeta:>8.3f} {ov * 100:>15.1f} {ov_lin * 100:>15.1f} "
              f"{rise * 1e3:>7.1f} {np.ptp(tau_m[k0:]):>11.1f}   "
              f"{g.kp_nm_per_rad:.4g}, {g.kd_nms_per_rad:.4g}, {g.kt_nm_per_rad:.4g}, {g.ks_nms_per_rad:.4g}")
    print(f"  best-damped PD: fastest PD (0.25 Hz grid, requested {best_bw_req:.2f} Hz) whose linear "
          f"step overshoots <= the state feedback's {sf_overshoot * 100:.1f} %: "
          f"{bandwidth_hz(linear, best, m22) / sf_bw:.2f} x the state-feedback bandwidth")
    ax_q.plot([], [], color="gray", lw=1.6, label="nonlinear 7-axis simulation (solid)")
    ax_q.plot([], [], color="gray", lw=1.2, ls="--",
              label=f"linear discrete analysis, gravity gradient {gamma:.0f} N m/rad (dashed)")
    ax_q.set_ylabel("axis 2 link position q2 - q2(0) (mrad)")
    ax_q.set_title(f"Fig. 5 analogue: PD vs state feedback, axis 2 at m22 max = {m22:.2f} kg m$^2$, "
                   f"{STEP_RAD * 1e3:.0f} mrad step", fontsize=11)
    ax_q.legend(loc="upper left", fontsize=8.5, framealpha=0.9)
    ax_q.set_ylim(-1.0, max(2.0 * STEP_RAD * 1e3, ax_q.get_ylim()[1]))
    for sign in (1, -1):
        ax_t.axhline(sign * tau_max, color="0.4", lw=0.8, ls="-.",
                     label=f"motor torque limit +-{tau_max:g} N m" if sign > 0 else None)
    ax_t.set_ylabel("axis 2 motor torque tau_m (N m)")
    ax_t.set_xlabel("time (s)")
    ax_t.legend(loc="upper right", fontsize=8.5, framealpha=0.9)
    for ax in (ax_q, ax_t):
        ax.grid(True, alpha=0.3)
    ax_t.set_xlim(0.0, FIG5_DURATION_S)
    fig.tight_layout()
    return save(fig, out / "fig5_pd_vs_state_feedback.png")


# ------------------------------------------------------------------------------ Fig. 7

def fig7(model, default, out: Path) -> Path:
    linear = joint_plant_linear(model, AXIS1)
    m_lo, m_hi = linear.link_inertia_min_kgm2, linear.link_inertia_max_kgm2
    fixed = default[AXIS1]
    cap_hz, how = SCHEDULE_CAP_HZ, ""
    schedule = fig7_schedule(model)
    traj = fig7_trajectory()
    tr_fixed = run(model, default, traj, FIG7_DURATION_S)
    tr_sched = run(model, default, traj, FIG7_DURATION_S, schedules={AXIS1: schedule})
    check_other_axes(tr_fixed, (AXIS1, AXIS2), "Fig. 7 run, fixed gains")  # axis 2 moves
    check_other_axes(tr_sched, (AXIS1, AXIS2), "Fig. 7 run, scheduled gains")
    t = tr_fixed.t_s
    m11 = np.array([model.mass_matrix(q)[AXIS1, AXIS1] for q in tr_fixed["q2_rad"]])
    # bandwidth of the active gains at the actual m11, every 50 ms
    ks = np.arange(0, t.size, 50)
    bw_fixed = np.array([bandwidth_hz(linear, fixed, float(m11[k])) for k in ks])
    bw_sched = np.array([bandwidth_hz(linear, schedule.gains[int(tr_sched["gain_index"][k, AXIS1])],
                                      float(m11[k])) for k in ks])

    fixed_rows, sched_rows = axis1_steps(tr_fixed), axis1_steps(tr_sched)
    print(f"Fig. 7: axis 1 steps of {AXIS1_STEP_RAD} rad every {AXIS1_STEP_PERIOD_S:g} s while axis 2 moves 90 -> 0 deg "
          f"({FIG7_MOVE_S[0]} s + {FIG7_MOVE_S[1]} s); m11 in [{m_lo:.3f}, {m_hi:.3f}] kg m^2")
    print(f"  schedule: bandwidth(m11) = min({cap_hz:g} Hz, 3 Hz (m11max/m11)^0.3), "
          f"{len(schedule.gains)} intervals, edges "
          + ", ".join(f"{e:.3g}" for e in schedule.edges_kgm2) + " kg m^2")
    print(f"  bandwidth at m11 max {m_hi:.2f}: fixed {bandwidth_hz(linear, fixed, m_hi):.2f} Hz, "
          f"scheduled {bandwidth_hz(linear, schedule.gains_at(m_hi), m_hi):.2f} Hz; "
          f"at m11 min {m_lo:.3f}: fixed {bandwidth_hz(linear, fixed, m_lo):.2f} Hz, "
          f"scheduled {bandwidth_hz(linear, schedule.gains_at(m_lo), m_lo):.2f} Hz")
    print(f"  {'step_at_s':>9} {'m11_kgm2':>9} {'overshoot_fixed_%':>17} {'overshoot_sched_%':>17} "
          f"{'rise_fixed_ms':>13} {'rise_sched_ms':>13}")
    for f, sc in zip(fixed_rows, sched_rows):
        ts, of, rf, osc, rsc = f.start_s, f.overshoot, f.rise_time_s, sc.overshoot, sc.rise_time_s
        k = int(round(ts / PERIOD_S))
        print(f"  {ts:>9.2f} {m11[k]:>9.3f} {of * 100:>17.1f} {osc * 100:>17.1f} "
              f"{rf * 1e3:>13.1f} {rsc * 1e3:>13.1f}")

    fig, (ax_q, ax_bw, ax_m) = plt.subplots(3, 1, figsize=(10, 9), sharex=True,
                                            gridspec_kw={"height_ratios": [3, 1.4, 1.6]})
    ax_q.plot(t, tr_fixed["q2d_rad"][:, AXIS1] * 1e3, color="k", lw=0.8, ls=":", label="set-point q2d")
    ax_q.plot(t, tr_fixed["q2_rad"][:, AXIS1] * 1e3, color="C0", lw=1.4,
              label="fixed gains (default)")
    ax_q.plot(t, tr_sched["q2_rad"][:, AXIS1] * 1e3, color="C1", lw=1.4,
              label=f"gains scheduled on m11 ({how}{len(schedule.gains)} intervals, max {cap_hz:g} Hz)")
    ax_q.set_ylabel("axis 1 link position q2 (mrad)")
    ax_q.set_ylim(-4.0, 16.0)
    ax_q.legend(loc="upper center", ncol=3, fontsize=8.5, framealpha=0.9)
    ax_q.set_title("Fig. 7 analogue: fixed vs scheduled gains on axis 1 while axis 2 moves 90 -> 0 deg",
                   fontsize=11)
    for f, sc in zip(fixed_rows, sched_rows):
        ts, of, osc = f.start_s, f.overshoot, sc.overshoot
        last = ts + 0.5 >= FIG7_DURATION_S
        ax_q.annotate(f"{max(of, 0) * 100:.0f}/{max(osc, 0) * 100:.0f}%",
                      (FIG7_DURATION_S - 0.02 if last else ts + 0.25, 13.0),
                      ha="right" if last else "center", fontsize=7.5, color="0.3")
    ax_q.text(0.005, 0.02, "labels: overshoot fixed/scheduled", transform=ax_q.transAxes,
              fontsize=7.5, color="0.3")

    ax_bw.step(t[ks], bw_fixed, where="post", color="C0", lw=1.4, label="fixed")
    ax_bw.step(t[ks], bw_sched, where="post", color="C1", lw=1.4, label="scheduled")
    ax_bw.set_ylabel("axis 1 bandwidth\nat m11(t) (Hz)")
    ax_bw.set_ylim(0, 1.15 * max(bw_fixed.max(), bw_sched.max()))
    ax_bw.legend(loc="upper left", fontsize=8.5, framealpha=0.9)

    ax_m.plot(t, m11, color="C4", lw=1.5, label="m11 (mass matrix along the run)")
    ax_m.set_ylabel("m11 (kg m$^2$)", color="C4")
    ax_m.set_xlabel("time (s)")
    ax_a = ax_m.twinx()
    ax_a.plot(t, np.degrees(tr_fixed["q2_rad"][:, AXIS2]), color="C2", lw=1.3, ls="--",
              label="axis 2 angle q2")
    ax_a.set_ylabel("axis 2 angle (deg)", color="C2")
    lines = ax_m.get_lines() + ax_a.get_lines()
    ax_m.legend(lines, [ln.get_label() for ln in lines], loc="center right", fontsize=8.5, framealpha=0.9)
    for ax in (ax_q, ax_bw, ax_m):
        ax.grid(True, alpha=0.3)
    ax_m.set_xlim(0.0, FIG7_DURATION_S)
    fig.tight_layout()
    return save(fig, out / "fig7_fixed_vs_scheduled.png")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "figures"), help="output directory")
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--gains", metavar="YAML", help="gains file for all axes (default: the shipped one)")
    src.add_argument("--designed-gains", action="store_true",
                     help=f"design robust state-feedback gains here (bw {DEFAULT_BANDWIDTH_HZ} Hz) "
                          "instead of reading a gains file")
    args = ap.parse_args(argv)
    out = Path(args.out)
    t0 = time.perf_counter()
    model = RobotModel.default()
    default, source = default_gains(model, args.gains, args.designed_gains)
    print(f"default gains: {source}")
    written = [fig5(model, default, out), fig7(model, default, out)]
    for p in written:
        print(f"wrote {p}")
    print(f"({time.perf_counter() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
