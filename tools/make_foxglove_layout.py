#!/usr/bin/env python3
"""Generate robot_bus/data/robot_emu.foxglove-layout.json: one Plot panel per axis with
the link position q2 and its set-point q2d (rad) and the joint torque tau (N m, on a
second axis), from the decoded channels a capture and the live view both carry
(robot_bus.capture.decoded), built with the Foxglove SDK's layout classes.

In Foxglove: Layouts > Import from file.  It works on a capture opened from a file
and on `robot-emu monitor --foxglove` alike.

    python tools/make_foxglove_layout.py          # write it
    python tools/make_foxglove_layout.py --check  # exit 1 if the file is out of date
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from robot_bus.capture.decoded import (JOINT_NAMES, JOINT_STATES_TOPIC,  # noqa: E402
                                       SET_POINTS_TOPIC)

LAYOUT_PATH = REPO / "robot_bus" / "data" / "robot_emu.foxglove-layout.json"
TORQUE_AXIS = "torque"


def series(axis_index: int) -> list[tuple[str, str, str]]:
    """(path, label, y axis) of one axis's plot; the paths name decoded.py's fields."""
    i = axis_index
    return [(f"{JOINT_STATES_TOPIC}.position[{i}]", f"q2 {i + 1} (rad)", ""),
            (f"{SET_POINTS_TOPIC}.q2d_rad[{i}]", f"q2d {i + 1} (rad)", ""),
            (f"{JOINT_STATES_TOPIC}.effort[{i}]", f"tau {i + 1} (N m)", TORQUE_AXIS)]


def build_layout():
    import foxglove.layouts as fl
    plots = []
    for i, _name in enumerate(JOINT_NAMES):
        paths = [fl.PlotSeries(value=path, label=label, y_axis_id=axis or None,
                               line_style="dashed" if "q2d" in label else None)
                 for path, label, axis in series(i)]
        plots.append(fl.SplitItem(content=fl.PlotPanel(
            title=f"axis {i + 1}: q2, q2d, tau",
            config=fl.PlotConfig(paths=paths, show_legend=True, legend_display="left",
                                 secondary_axes=[fl.PlotSecondaryAxis(id=TORQUE_AXIS,
                                                                      label="N m")]))))
    return fl.Layout(content=fl.SplitContainer(direction="column", items=plots))


def render() -> str:
    import json
    return json.dumps(json.loads(build_layout().to_json()), indent=1) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--check", action="store_true", help="exit 1 if the file is out of date")
    args = p.parse_args(argv)
    try:
        text = render()
    except ImportError as exc:
        print(f"error: the layout is built with the Foxglove SDK: pip install foxglove-sdk "
              f"({exc})", file=sys.stderr)
        return 2
    if args.check:
        if not LAYOUT_PATH.exists() or LAYOUT_PATH.read_text() != text:
            print(f"{LAYOUT_PATH} is out of date: run python tools/make_foxglove_layout.py",
                  file=sys.stderr)
            return 1
        return 0
    LAYOUT_PATH.write_text(text)
    print(f"wrote {LAYOUT_PATH.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
