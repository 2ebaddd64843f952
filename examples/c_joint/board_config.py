"""Write the C joint's config file (what a board knows of its own drive) from a robot-emu
run configuration: `robot-emu conformance joint-N --write-run-config RUN.json`, or a
launch's `logs/run_config.json`.

    python examples/c_joint/board_config.py RUN.json joint-3 > joint-3.conf

Standard library only: the values are the run configuration's, for joint N, in the
key = value lines c_joint reads (floats written so they parse back exactly).
"""
import json
import sys

KEYS = ("stiffness_nm_per_rad", "derivative_filter_s", "period_s", "gain_switch_time_constant_s",
        "motor_torque_rating_nm",
        "max_velocity_rad_per_s", "timeout_s", "command_grace_s", "heartbeat_period_s")
FRICTION = {"friction_coulomb_nm": "coulomb_nm", "friction_torque_dependent": "torque_dependent",
            "friction_viscous_nms_per_rad": "viscous_nms_per_rad",
            "friction_velocity_band_rad_per_s": "velocity_band_rad_per_s"}


def board_config(run_config: dict, axis: int) -> str:
    try:
        joint = next(j for j in run_config["derived"]["joints"] if j["axis"] == axis)
    except (KeyError, TypeError, StopIteration):
        raise SystemExit(f"error: no prepared joint-{axis} in the run configuration; expected "
                         f"one written by `robot-emu conformance joint-{axis} --write-run-config` "
                         f"or a launch's logs/run_config.json") from None
    if joint.get("variant", "fixed") != "fixed":
        raise SystemExit("error: the run configuration's joints run the float kernel; the C "
                         "joint runs the fixed-point one (use --variant fixed)")
    lines = [f"# joint-{axis}, from a robot-emu run configuration", f"axis = {axis}"]
    lines += [f"{k} = {float(joint[k])!r}" for k in KEYS]
    lines += [f"{k} = {float(joint['friction_compensation'][v])!r}" for k, v in FRICTION.items()]
    lo, hi = joint["position_limits_rad"]
    lines += [f"position_min_rad = {float(lo)!r}", f"position_max_rad = {float(hi)!r}",
              f"realtime = {1 if joint['pacing'] == 'realtime' else 0}"]
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    if len(argv) != 2 or not argv[1].startswith("joint-"):
        print(__doc__, file=sys.stderr)
        return 2
    try:
        with open(argv[0]) as f:
            doc = json.load(f)
        axis = int(argv[1].split("-", 1)[1])
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(board_config(doc, axis))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
