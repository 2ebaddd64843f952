"""`robot-emu simulate`: the single-process closed loop (no bus).

Runs a step or a trajectory on the emulated arm, writes the trace (every
signal, every cycle), a PNG plot and prints a per-axis summary.
"""
from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from joint_dsp.gains import design_pd, design_state_feedback
from plant import SENSOR_NOISE, FlexibleJointPlant, SensorModel
from robot_controller import Move
from robot_controller.central import joint_plant_linear
from robot_emu.commands import HelpFormatter
from robot_emu.closed_loop import ClosedLoop, format_summary, summarize
from robot_emu.config import (DERIVATIVE_FILTER_S, PERIOD_S, ConfigError, axes_argument,
                              check_feedforward_torque, scenario_schedules,
                              check_duration, check_seed, default_scenario, floats_argument,
                              load_gains, load_model, parse_scenario, read_yaml)

DESIGNS = ("file", "state-feedback", "passive", "pd")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="run the closed loop in one process and plot it",
        description="Run the emulated robot in one process: plant sensors -> 7 joint kernels "
                    "(C, eq. 6) -> plant, every 1 ms. Without options: every axis makes a "
                    "quintic point-to-point move, then holds (3 s).",
        formatter_class=HelpFormatter)
    p.add_argument("--config", metavar="SCENARIO.yaml",
                   help="scenario file (initial_q2_deg, moves, duration_s, variant, friction, ...); "
                        "flags below override it")
    p.add_argument("--axes", metavar="N[,N...]", help="axes (1..7) that move; others hold")
    p.add_argument("--step-deg", metavar="DEG[,DEG...]",
                   help="a step of this size on --axes at --start-s (instead of the default move)")
    p.add_argument("--move-deg", metavar="DEG[,DEG...]",
                   help="a quintic point-to-point move of this size on --axes")
    p.add_argument("--move-duration-s", type=float, default=1.0, help="duration of --move-deg")
    p.add_argument("--start-s", type=float, default=0.1, help="when the step or move starts")
    p.add_argument("--initial-deg", metavar="DEG,...", help="initial link angles q2 of all axes")
    p.add_argument("--duration-s", type=float, help="simulated time (default 3 s or the file's)")
    p.add_argument("--variant", choices=("fixed", "float"), help="kernel numerics (default fixed)")
    p.add_argument("--gains", metavar="GAINS.yaml",
                   help="gains file (default: the shipped gains of the lwr7)")
    p.add_argument("--design", choices=DESIGNS, default="file",
                   help="'file' uses --gains; the others design gains now at --bandwidth-hz")
    p.add_argument("--bandwidth-hz", metavar="HZ[,HZ...]",
                   help="closed-loop bandwidth per axis for --design (one value or seven)")
    p.add_argument("--no-friction", action="store_true", help="plant without friction (eq. 4)")
    p.add_argument("--no-friction-compensation", action="store_true",
                   help="joints do not compensate friction")
    p.add_argument("--sensor-noise", action="store_true", help="seeded sensor noise")
    p.add_argument("--no-feedforward", action="store_true",
                   help="the paper's set-point law: COMMAND carries g(q2d) and no velocity "
                        "(default: the planned velocity and the model's inverse dynamics)")
    p.add_argument("--seed", type=int, help="noise seed")
    p.add_argument("--urdf", help="robot URDF (with --drives) instead of the shipped lwr7")
    p.add_argument("--drives", help="drive-parameter YAML for --urdf")
    p.add_argument("--out", default="out/simulate", metavar="DIR",
                   help="where trace.npz (or --trace-format csv), plot.png and summary.txt go")
    p.add_argument("--trace-format", choices=("npz", "csv"), default="npz")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(run=run)


def build_scenario(args, model):
    n = model.n_joints
    scenario = (parse_scenario(read_yaml(args.config, "scenario"), n, args.config)
                if args.config else default_scenario(n))
    changes = {}
    if args.initial_deg or args.step_deg or args.move_deg:
        changes["source"] = ""    # the set-points come from flags now
    if args.initial_deg:
        changes["initial_q2_rad"] = np.radians(floats_argument(args.initial_deg, "--initial-deg", n))
    initial_rad = changes.get("initial_q2_rad", scenario.initial_q2_rad)
    if args.step_deg or args.move_deg:
        if not args.axes:
            raise ConfigError("--step-deg / --move-deg need --axes (e.g. --axes 2)")
        axes = axes_argument(args.axes, n)
        kind, text = ("step", args.step_deg) if args.step_deg else ("quintic", args.move_deg)
        sizes = floats_argument(text, "--step-deg" if args.step_deg else "--move-deg", len(axes))
        target = tuple(float(initial_rad[a]) + math.radians(d) for a, d in zip(axes, sizes))
        changes["moves"] = [Move(kind, axes, target, args.start_s,
                                 0.0 if kind == "step" else args.move_duration_s)]
    elif args.axes:
        raise ConfigError("--axes goes with --step-deg or --move-deg")
    if args.duration_s is not None:
        changes["duration_s"] = check_duration(args.duration_s, f"--duration-s {args.duration_s}")
    if args.variant:
        changes["variant"] = args.variant
    if args.no_friction:
        changes["friction"] = False
    if args.no_friction_compensation:
        changes["friction_compensation"] = False
    if args.sensor_noise:
        changes["sensor_noise"] = True
    if args.no_feedforward:
        changes["feedforward"] = False
    if args.seed is not None:
        changes["seed"] = check_seed(args.seed, f"--seed {args.seed}")
    return replace(scenario, **changes)


def build_gains(args, model):
    if args.design == "file":
        if args.bandwidth_hz:
            raise ConfigError("--bandwidth-hz goes with --design state-feedback|passive|pd")
        # validated at the period and filter the loop below runs with
        return list(load_gains(args.gains, model, period_s=PERIOD_S,
                               derivative_filter_s=DERIVATIVE_FILTER_S).gains)
    if args.gains:
        raise ConfigError("--gains goes with --design file (the default)")
    if not args.bandwidth_hz:
        raise ConfigError(f"--design {args.design} needs --bandwidth-hz")
    bandwidths = floats_argument(args.bandwidth_hz, "--bandwidth-hz", model.n_joints)
    gains = []
    for axis, bw in enumerate(bandwidths):
        if not bw > 0:
            raise ConfigError(f"--bandwidth-hz {args.bandwidth_hz}: every bandwidth must be > 0 Hz")
        plant = joint_plant_linear(model, axis)
        if args.design == "pd":
            gains.append(design_pd(plant, bw, period_s=PERIOD_S,
                                   derivative_filter_s=DERIVATIVE_FILTER_S))
        else:
            gains.append(design_state_feedback(plant, bw, keep_passivity=args.design == "passive",
                                               period_s=PERIOD_S,
                                               derivative_filter_s=DERIVATIVE_FILTER_S))
    return gains


def run(args) -> int:
    model = load_model(args.urdf, args.drives)
    scenario = build_scenario(args, model)
    trajectory = scenario.trajectory(model)
    gains = build_gains(args, model)
    if scenario.feedforward:
        check_feedforward_torque(trajectory, model, PERIOD_S)
    schedules = scenario_schedules(model, scenario, period_s=PERIOD_S,
                                   derivative_filter_s=DERIVATIVE_FILTER_S)
    noise = SENSOR_NOISE if scenario.sensor_noise else {}
    plant = FlexibleJointPlant(model, friction=scenario.friction,
                               sensor_model=SensorModel(model, seed=scenario.seed, **noise))
    plant.reset(trajectory.sample(0.0))
    loop = ClosedLoop(model, plant, gains, trajectory, variant=scenario.variant,
                      period_s=PERIOD_S, derivative_filter_s=DERIVATIVE_FILTER_S,
                      friction_compensation=scenario.friction_compensation,
                      schedules=schedules,
                      feedforward=scenario.feedforward)

    def progress(done, total):
        print(f"\r  cycle {done}/{total} ({100 * done / total:3.0f} %)", end="", file=sys.stderr,
              flush=True)

    if not args.quiet:
        print(f"simulating {model.name}: {scenario.duration_s:g} s, {scenario.variant}-point "
              f"kernel, friction {'on' if scenario.friction else 'off'}, compensation "
              f"{'on' if scenario.friction_compensation else 'off'}", file=sys.stderr)
    trace = loop.run(scenario.duration_s, None if args.quiet else progress)
    if not args.quiet:
        print(file=sys.stderr)
    out = Path(args.out)
    trace_path = trace.save(out / f"trace.{args.trace_format}")
    from robot_emu.plots import plot_trace  # matplotlib only when a plot is made
    moved = sorted({a for m in trajectory.moves for a in m.axes}) or list(range(model.n_joints))
    plot_path = plot_trace(trace, out / "plot.png", moved,
                           title=f"{model.name}: {scenario.variant}-point kernel")
    summary = format_summary(summarize(trace, trajectory))
    saturated = int(np.count_nonzero(trace["flags"] & 1))
    footer = (f"\nreal-time factor {trace.meta['real_time_factor']:.2f} "
              f"({trace.meta['wall_time_s']:.2f} s wall for {scenario.duration_s:g} s), "
              f"saturated samples {saturated}")
    (out / "summary.txt").write_text(summary + footer + "\n")
    print(summary + footer)
    print(f"trace: {trace_path}\nplot:  {plot_path}")
    return 0
