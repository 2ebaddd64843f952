"""Bus captures in MCAP: raw frames as ROS 2 CAN messages, decoded channels,
the emulator's configuration as metadata and attachments (docs/capture.md).

Conventions every part (recorder, replay, convert, capture info) shares:

- A capture channel is named after the bus: the SocketCAN device (``vcan0``,
  ``vcan1``), or ``<role>_bus`` (``robot_bus``, ``plant_bus``) on transports
  whose channel is no device name (udp_multicast groups, virtual).
- Metadata ``robot_emu.capture`` (written at the start of every file):
  software and protocol version, host, start time, and ``channels``: JSON
  ``{name: {"role", "interface", "channel", "port"}}``.
- Metadata ``robot_emu.recorder`` (written at a clean close): frames and
  interface drops per channel, rejected frames, duration.
- Attachments: ``run_config.json`` (the emulator's RunConfig, when known:
  model, drives, gains, scenario, pacing) and ``robot_bus.dbc``.
"""
from __future__ import annotations

from .frames import CaptureError, CapturedFrame

META_CAPTURE = "robot_emu.capture"
META_RECORDER = "robot_emu.recorder"
ATTACHMENT_RUN_CONFIG = "run_config.json"
ATTACHMENT_DBC = "robot_bus.dbc"


def capture_channel_name(interface: str, channel: str, role: str) -> str:
    """The name a bus gets in a capture (see the module docstring)."""
    if interface == "socketcan":
        return channel
    return f"{role}_bus"


__all__ = ["CaptureError", "CapturedFrame", "META_CAPTURE", "META_RECORDER",
           "ATTACHMENT_RUN_CONFIG", "ATTACHMENT_DBC", "capture_channel_name"]
