"""A deliberately broken joint DSP for the conformance tests: it takes a stale COMMAND
for the next cycle's instead of refusing it.

    python tests/nodes/trusting_joint.py AXIS RUN_CONFIG.json
"""
import sys

from joint_dsp.node import JointDspNode
from robot_bus import protocol as p
from robot_bus.node import run_node
from robot_emu.config import read_text
from robot_emu.wiring import Built, RunConfig, open_node_buses


class TrustingJoint(JointDspNode):
    def _on_command(self, data: bytes, now_ns: int) -> None:
        if self._last_sensor_cycle is not None and len(data) == p.COMMAND_LENGTH:
            c16 = int.from_bytes(data[:2], "little")
            if p.cycle_delta(c16, self._cycle_full) < 0:       # the bug
                data = ((self._cycle_full + 1) & 0xFFFF).to_bytes(2, "little") + bytes(data[2:])
        super()._on_command(data, now_ns)


if __name__ == "__main__":
    config = RunConfig.from_json(read_text(sys.argv[2], "run configuration"))
    node = TrustingJoint(Built(config).joint_config(int(sys.argv[1])))
    sys.exit(run_node(node, open_node_buses(node, config.bus)))
