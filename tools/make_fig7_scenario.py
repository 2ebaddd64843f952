#!/usr/bin/env python3
"""Write examples/fig7_scheduled.yaml: the paper's Fig. 7 run with axis 1's gains
scheduled on m11 (robot_emu.paper: the trajectory, the bandwidth law and the robust
designs per inertia interval), as a scenario any run takes:

    robot-emu launch --config examples/fig7_scheduled.yaml     # over the bus
    robot-emu simulate --config examples/fig7_scheduled.yaml   # in one process

    python tools/make_fig7_scenario.py           # design (~9 s) and write it
    python tools/make_fig7_scenario.py --check   # exit 1 if the file is not what it writes
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import yaml  # noqa: E402

SCENARIO_PATH = REPO / "examples" / "fig7_scheduled.yaml"
HEADER = ("# Fig. 7 (Albu-Schaeffer & Hirzinger 2001): axis 1 steps while axis 2 moves from 90 to\n"
          "# 0 deg and m11 falls from 10.3 to 0.1 kg m^2; axis 1's gains scheduled on m11 and\n"
          "# uploaded by the robot controller ahead of the cycle each one is for.\n"
          "# Written by: python tools/make_fig7_scenario.py\n")


def render() -> str:
    from robot_emu.paper import fig7_scenario_doc, fig7_schedule
    from robot_model import RobotModel
    doc = fig7_scenario_doc(fig7_schedule(RobotModel.default()))
    return HEADER + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare, do not write")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        same = SCENARIO_PATH.exists() and SCENARIO_PATH.read_text() == text
        print(f"{SCENARIO_PATH.relative_to(REPO)}: " + ("up to date" if same else "out of date"))
        return 0 if same else 1
    SCENARIO_PATH.write_text(text)
    print(f"wrote {SCENARIO_PATH.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
