#!/usr/bin/env python3
"""Cost of the joint law, the plant and the single-process closed loop.

Goal: the single-process loop (plant + 7 C joint laws + robot controller
terms, 1 ms period) must run at least 2x faster than real time.

Every measurement is repeated (--repeats, default 7) and the median and the
minimum over the repeats are printed; comparable things (float vs fixed, C vs
cffi, component vs loop) are measured in the same run and reported as ratios,
so the table stays meaningful on a shared, noisy machine.  The script never
fails on a timing: it always exits 0 and states whether the goal was met.

    python tools/bench_kernel.py [--repeats N] [--cycles N] [--quick]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from c_kernels._joint_law import ffi, lib
from joint_dsp.kernel import FrictionCompensation, JointLaw, JointLawBank, LawConfig
from plant import FlexibleJointPlant
from robot_controller import CentralTerms, Move, Trajectory
from robot_emu.closed_loop import ClosedLoop
from robot_model import RobotModel

PERIOD_S = 1e-3
REAL_TIME_GOAL = 10.0         # the single-process loop runs >= 10x real time (both kernels)
BENCH_AXIS = 1                # 0-based: the paper's axis 2 (Table 1)
FALLBACK_BANDWIDTHS_HZ = (3, 3, 4, 4, 10, 10, 20)
# a realistic operating point: arm at [0, 30, 0, -60, 0, 45, 0] deg
Q_HOME = np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 45.0, 0.0])


def default_gains(model: RobotModel):
    """Shipped default gains; designed in place if the gains file is not there yet."""
    try:
        from robot_emu.config import load_gains
        return list(load_gains(None, model).gains), "robot_emu/data/lwr7_gains.yaml"
    except (FileNotFoundError, OSError):
        from joint_dsp.gains import design_robust_state_feedback
        from robot_controller.central import joint_plant_linear
        gains = [design_robust_state_feedback(joint_plant_linear(model, a), bw).gains
                 for a, bw in enumerate(FALLBACK_BANDWIDTHS_HZ[:model.n_joints])]
        return gains, f"designed (robust state feedback, bw {FALLBACK_BANDWIDTHS_HZ} Hz; gains file missing)"


@dataclass
class Timing:
    median: float
    minimum: float


def repeat(fn, repeats: int) -> Timing:
    """fn() -> one measurement (already per call / per cycle); median and min over repeats."""
    fn()  # warm-up, not counted
    values = [fn() for _ in range(repeats)]
    return Timing(statistics.median(values), min(values))


def per_call_ns(fn, n: int) -> float:
    t0 = time.perf_counter_ns()
    for _ in range(n):
        fn()
    return (time.perf_counter_ns() - t0) / n


def law_configs(model: RobotModel, gains, friction_compensation: bool = True) -> list[LawConfig]:
    configs = []
    for d, g in zip(model.drives, gains):
        fc = (FrictionCompensation(coulomb_nm=d.coulomb_friction_nm,
                                   torque_dependent=d.torque_dependent_friction,
                                   viscous_nms_per_rad=d.viscous_friction_nms_per_rad)
              if friction_compensation else FrictionCompensation())
        configs.append(LawConfig(gains=g, stiffness_nm_per_rad=d.stiffness_nm_per_rad,
                                 motor_torque_limit_nm=d.motor_torque_limit_nm,
                                 friction_compensation=fc, period_s=PERIOD_S))
    return configs


def operating_point(model: RobotModel):
    """Sensor values and set-point of a loaded arm a little off its set-point."""
    k = model.drive_vector("stiffness_nm_per_rad")
    g = model.gravity(Q_HOME)
    q2 = Q_HOME - 1e-3
    q1 = q2 + g / k + 2e-4
    tau = k * (q1 - q2)
    return q1, q2, tau, Q_HOME.copy(), g


def c_structs(bank: JointLawBank, joint: int):
    """Standalone ffi param/input structs copied from one joint of a bank."""
    prefix = "jlq" if bank.variant == "fixed" else "jlf"
    params = ffi.new(f"{prefix}_params_t *")
    inputs = ffi.new(f"{prefix}_input_t *")
    for name in bank.raw_params.dtype.names:
        setattr(params, name, bank.raw_params[joint][name].item())
    for name in bank.raw_inputs.dtype.names:
        setattr(inputs, name, bank.raw_inputs[joint][name].item())
    return params, inputs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=None, help="repeats per measurement (default 7, quick 3)")
    ap.add_argument("--cycles", type=int, default=None,
                    help="closed-loop cycles per repeat (default 2000 = 2 s simulated, quick 300)")
    ap.add_argument("--quick", action="store_true", help="small counts for a smoke run (< 60 s)")
    ap.add_argument("--json", metavar="FILE", help="also write every row as JSON")
    args = ap.parse_args(argv)
    repeats = args.repeats or (3 if args.quick else 7)
    cycles = args.cycles or (300 if args.quick else 2000)
    n_c = 20_000 if args.quick else 200_000        # C-timed calls per repeat
    n_py = 2_000 if args.quick else 20_000         # cffi calls per repeat
    n_plant = 100 if args.quick else 500           # plant cycles per repeat
    if repeats < 1 or cycles < 1:
        ap.error("--repeats and --cycles must be >= 1")

    wall0 = time.perf_counter()
    model = RobotModel.default()
    n = model.n_joints
    gains, gains_source = default_gains(model)
    configs = law_configs(model, gains)
    q1, q2, tau, q2d, g = operating_point(model)

    rows = []   # (section, name, median, min, unit, note)

    def add(section, name, t: Timing, unit, note=""):
        rows.append((section, name, t.median, t.minimum, unit, note))

    # ---- C law, timed in C ----------------------------------------------------------
    c_ns = {}
    for variant in ("float", "fixed"):
        bank = JointLawBank(configs, variant)
        bank.step(q1, q2, tau, q2d, g)          # fills raw_inputs with the operating point
        params, inputs = c_structs(bank, BENCH_AXIS)
        bench = lib.jlq_bench_ns_per_call if variant == "fixed" else lib.jlf_bench_ns_per_call
        c_ns[variant] = repeat(lambda: bench(params, inputs, n_c), repeats)
    add("C law (timed in C)", "jlf_step, 1 joint", c_ns["float"], "ns/call")
    add("C law (timed in C)", "jlq_step, 1 joint", c_ns["fixed"], "ns/call",
        f"fixed/float {c_ns['fixed'].median / c_ns['float'].median:.2f}")

    # ---- through cffi ---------------------------------------------------------------
    py = {}
    for variant in ("float", "fixed"):
        law = JointLaw(configs[BENCH_AXIS], variant)
        a = BENCH_AXIS
        args1 = (float(q1[a]), float(q2[a]), float(tau[a]), float(q2d[a]), float(g[a]))
        py["scalar", variant] = repeat(lambda: per_call_ns(lambda: law.step(*args1), n_py), repeats)
        bank = JointLawBank(configs, variant)
        bank.step(q1, q2, tau, q2d, g)
        py["raw", variant] = repeat(lambda: per_call_ns(bank.step_raw, n_py), repeats)
        py["bank", variant] = repeat(lambda: per_call_ns(lambda: bank.step(q1, q2, tau, q2d, g), n_py),
                                     repeats)
    for variant, cname in (("float", "jlf"), ("fixed", "jlq")):
        c = c_ns[variant].median
        add("cffi", f"JointLaw.step, 1 joint, {variant}", py["scalar", variant], "ns/call",
            f"{py['scalar', variant].median / c:.0f}x the C cost")
        add("cffi", f"JointLawBank.step_raw, {n} joints, {variant}", py["raw", variant], "ns/cycle",
            f"{py['raw', variant].median / (n * c):.1f}x the C cost of {n} {cname}_step")
        add("cffi", f"JointLawBank.step, {n} joints, {variant}", py["bank", variant], "ns/cycle",
            f"{py['bank', variant].median / (n * c):.0f}x the C cost of {n} {cname}_step")
    rows.append(("cffi", "fixed/float: JointLaw.step {:.2f}, JointLawBank.step {:.2f}".format(
        py["scalar", "fixed"].median / py["scalar", "float"].median,
        py["bank", "fixed"].median / py["bank", "float"].median), None, None, "", ""))

    # ---- plant ----------------------------------------------------------------------
    plant_t = {}
    for friction in (True, False):
        plant = FlexibleJointPlant(model, friction=friction)
        plant.reset(Q_HOME)
        tau_hold = model.gravity(Q_HOME)          # holds the arm at rest at its equilibrium

        def run_plant(plant=plant, tau_hold=tau_hold):
            plant.reset(Q_HOME)
            t0 = time.perf_counter_ns()
            for _ in range(n_plant):
                plant.step(tau_hold, PERIOD_S)
            return (time.perf_counter_ns() - t0) / n_plant / 1e3
        plant_t[friction] = repeat(run_plant, repeats)
    substeps = plant.substeps_for(PERIOD_S)
    plant_t["sensors"] = repeat(lambda: per_call_ns(plant.read_sensors, n_py) / 1e3, repeats)
    central = CentralTerms(model)
    plant_t["gravity"] = repeat(lambda: per_call_ns(lambda: central.gravity_nm(q2d), n_py) / 1e3, repeats)
    add("plant", f"FlexibleJointPlant.step 1 ms, friction on ({substeps} RK4 sub-steps)",
        plant_t[True], "us/cycle")
    add("plant", "FlexibleJointPlant.step 1 ms, friction off", plant_t[False], "us/cycle",
        f"on/off {plant_t[True].median / plant_t[False].median:.2f}")
    add("plant", "FlexibleJointPlant.read_sensors", plant_t["sensors"], "us/call")
    add("plant", "controller gravity g(q2d) (CentralTerms)", plant_t["gravity"], "us/call")

    # ---- single-process closed loop ----------------------------------------------------
    duration_s = cycles * PERIOD_S
    target = tuple(float(v) for v in Q_HOME + np.radians([30.0, 20.0, 30.0, 25.0, 40.0, -30.0, 45.0]))
    move_s = max(0.5 * duration_s, PERIOD_S)
    traj = Trajectory(Q_HOME, [Move("quintic", tuple(range(n)), target, 0.1 * duration_s, move_s)])
    loop_t = {}
    rtf = {}
    for variant in ("float", "fixed"):
        plant = FlexibleJointPlant(model, friction=True)
        loop = ClosedLoop(model, plant, gains, traj, variant=variant, friction_compensation=True)

        def run_loop(plant=plant, loop=loop):
            plant.reset(Q_HOME)
            loop.laws.reset()
            trace = loop.run(duration_s)
            return trace.meta["wall_time_s"] / cycles * 1e6
        loop_t[variant] = repeat(run_loop, repeats)
        rtf[variant] = Timing(PERIOD_S * 1e6 / loop_t[variant].median, PERIOD_S * 1e6 / loop_t[variant].minimum)
    parts = plant_t[True].median + plant_t["sensors"].median + plant_t["gravity"].median
    for variant in ("float", "fixed"):
        t = loop_t[variant]
        add("closed loop", f"ClosedLoop.run, {variant} kernels, friction + comp.", t, "us/cycle",
            f"{t.median / (PERIOD_S * 1e6) * 100:.0f}% of the 1 ms budget")
        rows.append(("closed loop", f"  real-time factor, {variant}", rtf[variant].median,
                     rtf[variant].minimum, "x real time", "min column = best repeat"))
    rows.append(("closed loop", "fixed/float loop cost {:.2f}; plant+sensors+gravity = {:.0f}% of the float loop".format(
        loop_t["fixed"].median / loop_t["float"].median,
        parts / loop_t["float"].median * 100), None, None, "", ""))

    # ---- report -----------------------------------------------------------------------
    print("bench_kernel: joint law, plant and single-process loop cost")
    print(f"  {n}-axis {model.name}, period {PERIOD_S * 1e3:g} ms, gains: {gains_source}")
    print(f"  {repeats} repeats per row (median and min); C: {n_c} calls/repeat, cffi: {n_py} "
          f"calls/repeat, plant: {n_plant} cycles/repeat, loop: {cycles} cycles/repeat")
    print(f"  law timed on axis {BENCH_AXIS + 1} with friction compensation on")
    width = 68
    section = None
    for sec, name, med, mn, unit, note in rows:
        if sec != section:
            print(f"\n[{sec}]")
            print(f"  {'':<{width}} {'median':>10} {'min':>10}  {'unit':<12} ratio")
            section = sec
        if med is None:
            print(f"  {name}")
            continue
        print(f"  {name:<{width}} {med:>10.2f} {mn:>10.2f}  {unit:<12} {note}")

    worst = min(rtf["float"].median, rtf["fixed"].median)
    verdict = "MET" if worst >= REAL_TIME_GOAL else "NOT MET"
    print(f"\nGoal: single-process loop >= {REAL_TIME_GOAL:g}x faster than real time: {verdict} "
          f"(median {rtf['float'].median:.2f}x float, {rtf['fixed'].median:.2f}x fixed; "
          f"budget {PERIOD_S * 1e6 / REAL_TIME_GOAL:.0f} us/cycle)")
    print(f"(benchmark wall time {time.perf_counter() - wall0:.1f} s)")
    if args.json:
        record = {"meta": {"model": model.name, "period_s": PERIOD_S, "gains": gains_source,
                           "repeats": repeats, "cycles": cycles, "cpus": os.cpu_count(),
                           "python": platform.python_version()},
                  "rows": [{"section": sec, "name": name.strip(), "median": med, "min": mn,
                            "unit": unit, "note": note}
                           for sec, name, med, mn, unit, note in rows if med is not None],
                  "goal": {"real_time_factor": REAL_TIME_GOAL, "met": worst >= REAL_TIME_GOAL,
                           "float_x": rtf["float"].median, "fixed_x": rtf["fixed"].median}}
        try:
            Path(args.json).write_text(json.dumps(record, indent=1) + "\n")
        except OSError as exc:
            print(f"error: --json {args.json}: cannot write it ({exc.strerror}); the table "
                  f"above is the whole result", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
