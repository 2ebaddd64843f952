"""A deliberately broken robot controller for the conformance tests: it stamps every
COMMAND with the cycle before its SYNC's.

    python tests/nodes/late_stamp_controller.py RUN_CONFIG.json
"""
import sys

from robot_bus import protocol as p
from robot_bus.node import run_node
from robot_emu.config import read_text
from robot_emu.wiring import Built, RunConfig, build_node, open_node_buses


def broken(node):
    send = node.send

    def send_stamped_late(role, cob, data, fd=False):
        if cob == p.COMMAND_ID:                                   # the bug
            c16 = (int.from_bytes(data[:2], "little") - 1) & 0xFFFF
            data = c16.to_bytes(2, "little") + bytes(data[2:])
        send(role, cob, data, fd)
    node.send = send_stamped_late
    return node


if __name__ == "__main__":
    config = RunConfig.from_json(read_text(sys.argv[1], "run configuration"))
    node = broken(build_node("robot-controller", Built(config)))
    sys.exit(run_node(node, open_node_buses(node, config.bus)))
