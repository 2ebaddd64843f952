"""Opening the buses: every node talks through python-can's ``can.Bus``.

Two buses, by role:

- ``robot``: SYNC, COMMAND, STATUS and the services; the robot's fieldbus.
- ``plant``: SENSORS and MOTOR_TORQUE; the wiring inside each joint, kept off
  the robot bus and out of its load (DESIGN.md section 4).  It may be the same
  bus as ``robot`` (the ID ranges do not overlap).

Interfaces:

- ``socketcan``: vcan0 / vcan1 (or real can0); kernel filters, so a node only
  wakes for its own frames.  The production target.
- ``udp_multicast``: python-can's cross-process bus for hosts without
  SocketCAN.  Always host-local: ``hop_limit=0`` (TTL 0), so frames reach every
  process on this host and never a network; only ``allow_lan=True`` changes that
  and nothing in this project asks for it.  Each bus gets its own UDP port,
  because a Linux socket bound to a port receives every group joined on it.
- ``virtual``: in one process (tests, the single-process harness).

Interface and channels come from flags, a config file, or python-can's own
configuration (``CAN_INTERFACE``/``CAN_CHANNEL``, ``~/.canrc``, ``/etc/can.conf``);
``bus_config`` picks socketcan when vcan0 exists, else udp_multicast, and says why.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable, Mapping

import can

from .protocol import RobotBusError

INTERFACES = ("socketcan", "udp_multicast", "virtual")
ROLES = ("robot", "plant")
UDP_DEFAULT_GROUPS = {"robot": "239.74.163.2", "plant": "239.74.163.3"}
UDP_DEFAULT_PORTS = {"robot": 43113, "plant": 43114}
SOCKETCAN_DEFAULT_CHANNELS = {"robot": "vcan0", "plant": "vcan1"}


class TransportError(RobotBusError):
    """A bus that cannot be opened or is configured wrongly."""


@dataclass(frozen=True)
class BusEndpoint:
    """One bus: interface, channel and (udp_multicast only) port."""

    interface: str
    channel: str
    port: int | None = None

    def describe(self) -> str:
        port = f":{self.port}" if self.port is not None else ""
        return f"{self.interface} {self.channel}{port}"

    def same_bus(self, other: "BusEndpoint") -> bool:
        return (self.interface, self.channel, self.port) == (other.interface, other.channel, other.port)


@dataclass(frozen=True)
class BusConfig:
    """The robot bus and the plant bus of one emulated robot."""

    robot: BusEndpoint
    plant: BusEndpoint
    fd: bool = True
    reason: str = ""          # why this configuration was chosen (printed by the launcher)
    allow_lan: bool = False   # udp_multicast beyond this host; never set by this project

    def endpoint(self, role: str) -> BusEndpoint:
        if role not in ROLES:
            raise TransportError(f"bus role {role!r} is not one of {', '.join(ROLES)}")
        return getattr(self, role)

    def to_dict(self) -> dict:
        return {"interface": self.robot.interface,
                "robot": {"channel": self.robot.channel, "port": self.robot.port},
                "plant": {"interface": self.plant.interface, "channel": self.plant.channel,
                          "port": self.plant.port},
                "fd": self.fd}

    @classmethod
    def from_dict(cls, d: Mapping) -> "BusConfig":
        robot = d["robot"]
        plant = d["plant"]
        return cls(BusEndpoint(d["interface"], robot["channel"], robot.get("port")),
                   BusEndpoint(plant.get("interface", d["interface"]), plant["channel"],
                               plant.get("port")),
                   fd=d.get("fd", True))

    def describe(self) -> str:
        if self.robot.same_bus(self.plant):
            return f"robot and plant bus: {self.robot.describe()}"
        return f"robot bus: {self.robot.describe()}, plant bus: {self.plant.describe()}"


def socketcan_available(channel: str = "vcan0") -> bool:
    """True if this kernel has SocketCAN and ``channel`` exists."""
    if not Path(f"/sys/class/net/{channel}").exists():
        return False
    import socket
    try:
        s = socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError):
        return False
    s.close()
    return True


def bus_config(interface: str | None = None, robot_channel: str | None = None,
               plant_channel: str | None = None, *, robot_port: int | None = None,
               plant_port: int | None = None, fd: bool = True,
               environ: Mapping[str, str] | None = None) -> BusConfig:
    """Build a BusConfig from flags, then python-can's environment, then the defaults."""
    reason = ""
    if interface is None and environ is None:
        # python-can's own configuration: CAN_INTERFACE / CAN_CHANNEL, then
        # /etc/can.conf, ~/.can, ~/.canrc
        found = {**can.util.load_file_config(), **can.util.load_environment_config()}
        found.setdefault("interface", found.get("bustype"))
        if found.get("interface"):
            interface = found["interface"]
            reason = "from python-can's configuration (CAN_INTERFACE or ~/.canrc)"
            if robot_channel is None and found.get("channel") is not None:
                robot_channel = str(found["channel"])
    elif interface is None and environ.get("CAN_INTERFACE"):
        interface = environ["CAN_INTERFACE"]
        reason = "from CAN_INTERFACE"
        if robot_channel is None and environ.get("CAN_CHANNEL"):
            robot_channel = environ["CAN_CHANNEL"]
    if interface is None:
        if socketcan_available(robot_channel or "vcan0"):
            interface = "socketcan"
            reason = f"{robot_channel or 'vcan0'} exists"
        else:
            interface = "udp_multicast"
            reason = "no SocketCAN vcan0 on this host"
    if interface not in INTERFACES:
        raise TransportError(f"interface {interface!r} is not supported; use one of "
                             f"{', '.join(INTERFACES)}")
    if interface == "socketcan":
        robot = BusEndpoint(interface, robot_channel or SOCKETCAN_DEFAULT_CHANNELS["robot"])
        plant = BusEndpoint(interface, plant_channel or SOCKETCAN_DEFAULT_CHANNELS["plant"])
    elif interface == "udp_multicast":
        robot = BusEndpoint(interface, robot_channel or UDP_DEFAULT_GROUPS["robot"],
                            robot_port or UDP_DEFAULT_PORTS["robot"])
        plant_default_port = (robot.port + 1) if robot_port else UDP_DEFAULT_PORTS["plant"]
        plant = BusEndpoint(interface, plant_channel or UDP_DEFAULT_GROUPS["plant"],
                            plant_port or plant_default_port)
    else:
        robot = BusEndpoint(interface, robot_channel or "robot")
        plant = BusEndpoint(interface, plant_channel or "plant")
    reason = reason or f"interface {interface}"
    if interface == "udp_multicast":
        reason += "; host-local udp_multicast: hop_limit=0, nothing leaves this machine"
    return BusConfig(robot, plant, fd=fd, reason=reason)


def open_bus(endpoint: BusEndpoint, *, fd: bool = True, filters: Iterable[int] | None = None,
             allow_lan: bool = False, receive_own_messages: bool = False) -> can.BusABC:
    """``can.Bus`` for one endpoint.

    ``filters``: the standard COB-IDs this node wants (exact match; kernel
    filters on socketcan, python-can's software filter elsewhere).  None: all.
    """
    can_filters = None
    if filters is not None:
        can_filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(set(filters))]
    kwargs: dict = {"fd": fd, "can_filters": can_filters}
    if endpoint.interface == "udp_multicast":
        kwargs["hop_limit"] = 1 if allow_lan else 0
        kwargs["port"] = endpoint.port or UDP_DEFAULT_PORTS["robot"]
    elif endpoint.interface == "virtual":
        kwargs["receive_own_messages"] = receive_own_messages
        kwargs.pop("fd")
    elif endpoint.interface == "socketcan":
        kwargs["receive_own_messages"] = receive_own_messages
    try:
        bus = can.Bus(interface=endpoint.interface, channel=endpoint.channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        hint = ""
        if endpoint.interface == "socketcan":
            hint = (f" (does {endpoint.channel} exist and is it up? "
                    f"`ip link add dev {endpoint.channel} type vcan && ip link set {endpoint.channel} "
                    f"mtu 72 up`; this host's kernel may have no SocketCAN at all: use "
                    f"--interface udp_multicast or tools/vcan_guest.py)")
        raise TransportError(f"cannot open {endpoint.describe()}: {exc}{hint}") from exc
    if endpoint.interface == "udp_multicast":
        enlarge_receive_buffer(bus)
    return bus


UDP_RECEIVE_BUFFER_BYTES = 8 << 20


def enlarge_receive_buffer(bus, size_bytes: int = UDP_RECEIVE_BUFFER_BYTES) -> None:
    """Give a bus's socket (udp_multicast or socketcan) a larger receive buffer.

    Every udp_multicast node receives every frame; the default ~200 kB socket
    buffer (~250 datagrams) overflows when a node is busy for ~10 ms (a gain
    validation, a loaded host) and frames are lost.  8 MB holds seconds of
    traffic.  python-can keeps the socket private, hence the attribute walk.
    """
    import socket
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None) or getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return
    for option in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if option is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, size_bytes)
            return
        except OSError:
            continue


def with_ports(config: BusConfig, robot_port: int) -> BusConfig:
    """The same config on other UDP ports (tests run side by side without sharing a bus)."""
    return replace(config, robot=replace(config.robot, port=robot_port),
                   plant=replace(config.plant, port=robot_port + 1))
