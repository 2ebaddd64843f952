"""The setup keys of a test scenario that put its run on a real bus, as command-line
options: `robot-emu test --interface ...` and pytest's `--robot-emu-interface ...` both
read this table.  Standard library only: the pytest plugin loads it at pytest's start.
"""
from __future__ import annotations

# (setup key, type, metavar, help); the values are validated as a file's setup is
BUS_SETUP_OPTIONS = (
    ("interface", str, "NAME", "socketcan or udp_multicast: the nodes as processes on this "
                               "bus, as `robot-emu launch` runs them (default: in this process)"),
    ("channel", str, "NAME", "robot bus channel (vcan0; udp_multicast: a multicast group)"),
    ("plant_channel", str, "NAME", "plant bus channel (vcan1)"),
    ("port", int, "PORT", "udp_multicast: UDP port of the robot bus, the plant bus takes "
                          "PORT + 1 (default: a random one per run)"),
    ("external", str, "NODES", "comma list of joints not started here, e.g. joint-3: your "
                               "board or node joins the bus"),
    ("startup_timeout_s", float, "S", "how long the robot controller waits for every node's "
                                      "boot-up heartbeat (default 30 s)"),
)


def option_name(key: str, prefix: str = "") -> str:
    """--interface, --plant-channel (prefix 'robot-emu-': --robot-emu-plant-channel)."""
    return f"--{prefix}{key.replace('_', '-')}"


def setup_from(values: dict) -> dict:
    """{setup key: option value} -> a file's setup keys: unset ones left out, external
    as a list of node names."""
    setup = {key: value for key, value in values.items() if value is not None}
    if "external" in setup:
        setup["external"] = [n.strip() for n in str(setup["external"]).split(",") if n.strip()]
    return setup
