"""Opening the buses: every node talks through python-can's ``can.Bus``.

Two buses, by role:

- ``robot``: SYNC, COMMAND, STATUS and the services; the robot's fieldbus.
- ``plant``: SENSORS and MOTOR_TORQUE; the wiring inside each joint, kept off
  the robot bus and out of its load (docs/protocol.md, bus time).  It may be the same
  bus as ``robot`` (the ID ranges do not overlap).

Interfaces:

- ``socketcan``: vcan0 / vcan1 (or real can0); kernel filters, so a node only
  wakes for its own frames.  The production target.
- ``udp_multicast``: python-can's cross-process bus for hosts without
  SocketCAN.  Always host-local: ``hop_limit=0`` (TTL 0), so frames reach every
  process on this host and never a network.  Each bus gets its own UDP port,
  because a Linux socket bound to a port receives every group joined on it.
  A node's socket carries a BPF filter on the CAN ID (``udp_datagram``), so
  like on socketcan it wakes only for its own frames.
- ``virtual``: in one process (tests, the single-process harness).

Interface and channels come from flags, a config file, or python-can's own
configuration (``CAN_INTERFACE``/``CAN_CHANNEL``, ``~/.canrc``, ``/etc/can.conf``);
``bus_config`` picks socketcan when vcan0 exists, else udp_multicast, and says why.
"""
from __future__ import annotations

import errno
import select
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from collections import Counter
from typing import Iterable, Mapping, Sequence

import can

from .protocol import RobotBusError

INTERFACES = ("socketcan", "udp_multicast", "virtual")
ROLES = ("robot", "plant")
UDP_DEFAULT_GROUPS = {"robot": "239.74.163.2", "plant": "239.74.163.3"}
UDP_DEFAULT_PORTS = {"robot": 43113, "plant": 43114}
SOCKETCAN_DEFAULT_CHANNELS = {"robot": "vcan0", "plant": "vcan1"}


class TransportError(RobotBusError):
    """A bus that cannot be opened or is configured wrongly."""

    os_error: OSError | None = None     # the operating system's refusal, when there was one
    endpoint: "BusEndpoint | None" = None


def os_error_of(exc: BaseException) -> OSError | None:
    """The OSError in an exception's cause chain (python-can wraps it), or None."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, OSError):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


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
    reason: str = field(default="", compare=False)   # why it was chosen (the launcher prints it)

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
             receive_own_messages: bool = False) -> can.BusABC:
    """``can.Bus`` for one endpoint.

    ``filters``: the standard COB-IDs this node wants (exact match; kernel
    filters on socketcan, a socket filter on udp_multicast (``udp_datagram``),
    python-can's software filter on virtual and behind both).  None: all.
    """
    can_filters = None
    if filters is not None:
        can_filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(set(filters))]
    kwargs: dict = {"fd": fd, "can_filters": can_filters}
    if endpoint.interface == "udp_multicast":
        kwargs["hop_limit"] = 0            # host-local: nothing leaves this machine
        kwargs["port"] = endpoint.port or UDP_DEFAULT_PORTS["robot"]
    elif endpoint.interface == "virtual":
        kwargs["receive_own_messages"] = receive_own_messages
        kwargs.pop("fd")
    elif endpoint.interface == "socketcan":
        kwargs["receive_own_messages"] = receive_own_messages
    try:
        bus = can.Bus(interface=endpoint.interface, channel=endpoint.channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        _quiet_half_built_bus(exc)
        hint = ""
        os_error = os_error_of(exc)
        if endpoint.interface == "socketcan":
            hint = (f" (does {endpoint.channel} exist and is it up? "
                    f"`ip link add dev {endpoint.channel} type vcan && ip link set {endpoint.channel} "
                    f"mtu 72 up`; this host's kernel may have no SocketCAN at all: use "
                    f"--interface udp_multicast or tools/vcan_guest.py)")
        elif endpoint.interface == "udp_multicast" and os_error is not None and \
                os_error.errno == errno.EADDRINUSE:
            port = kwargs["port"]
            hint = (f" (another program holds UDP port {port} without SO_REUSEADDR and "
                    f"SO_REUSEPORT; `ss -uanp 'sport = :{port}'` names it)")
        # python-can says only "could not create or configure socket"; the OS error is its cause
        why = f"{exc}: {os_error}" if os_error is not None and os_error is not exc else str(exc)
        err = TransportError(f"cannot open {endpoint.describe()}: {why}{hint}")
        err.os_error, err.endpoint = os_error, endpoint
        raise err from exc
    if endpoint.interface == "udp_multicast":
        enlarge_receive_buffer(bus)
        if filters is not None:
            _filter_in_kernel(bus, endpoint, filters)
    return bus


_filter_warned: set[str] = set()


def _filter_in_kernel(bus, endpoint: BusEndpoint, filters: Iterable[int]) -> None:
    """A socket filter, so the node is woken only by its own frames (as on socketcan);
    python-can's software filter stays behind it for what the kernel lets through."""
    from . import udp_datagram
    try:
        udp_datagram.attach(bus, filters)
    except udp_datagram.FilterUnavailable as exc:
        reason = str(exc)
        if reason not in _filter_warned:     # once per process, not per bus
            _filter_warned.add(reason)
            print(f"warning: {endpoint.describe()}: no kernel-side CAN ID filter ({reason}); "
                  f"every frame of the bus wakes this node", file=sys.stderr)


def _quiet_half_built_bus(exc: BaseException) -> None:
    """python-can's bus constructor fails after BusABC.__init__; the half-built bus would
    log "... was not properly shut down" when collected, after our one error line."""
    tb = exc.__traceback__
    while tb is not None:
        obj = tb.tb_frame.f_locals.get("self")
        if isinstance(obj, can.BusABC):
            obj._is_shutdown = True
        tb = tb.tb_next


UDP_RECEIVE_BUFFER_BYTES = 8 << 20


def enlarge_receive_buffer(bus, size_bytes: int = UDP_RECEIVE_BUFFER_BYTES) -> int | None:
    """Give a bus's socket (udp_multicast or socketcan) a larger receive buffer; returns
    the size granted (bytes), None if the bus has no socket.

    The default ~200 kB socket buffer (~250 datagrams) overflows when a node or a
    recorder is busy for ~10 ms (a gain validation, a loaded host) and frames are
    lost.  8 MB holds seconds of traffic.  Without CAP_NET_ADMIN (SO_RCVBUFFORCE) the kernel caps the size at
    net.core.rmem_max, silently: the caller compares what it got.
    """
    import socket

    from .compat import CompatError, udp_multicast_socket
    sock = getattr(bus, "socket", None)             # socketcan: public
    if not isinstance(sock, socket.socket):
        try:
            sock = udp_multicast_socket(bus)
        except CompatError:
            return None
    for option in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if option is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, size_bytes)
            break
        except OSError:
            continue
    # the kernel reports twice what it grants (the doubling covers its bookkeeping)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) // 2


# --- checks before a run: is the bus ours, and can it carry CAN FD? ------------------

SYSFS_NET = Path("/sys/class/net")
IFF_UP = 0x1
ARPHRD_CAN = 280
CANFD_MTU, CAN_MTU = 72, 16


def socketcan_kernel_problem() -> str | None:
    """Why this kernel cannot give a SocketCAN socket, or None."""
    import socket
    try:
        s = socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError) as exc:
        return (f"this kernel has no SocketCAN (socket(AF_CAN): {exc}); use --interface "
                f"udp_multicast, or tools/vcan_guest.py for a guest that has it")
    s.close()
    return None


def socketcan_interface_problem(channel: str, *, fd: bool = True,
                                sysfs: str | Path = SYSFS_NET) -> str | None:
    """What keeps ``channel`` from carrying the robot's frames, or None.

    From sysfs: it exists, is a CAN interface, is up, and has the CAN FD MTU
    72 (an interface with the classic MTU 16 refuses every FD frame).
    """
    d = Path(sysfs) / channel
    create = f"`ip link add dev {channel} type vcan && ip link set {channel} mtu 72 up`"
    if not d.exists():
        return f"{channel} does not exist; create it: {create}"
    try:
        mtu = int((d / "mtu").read_text().strip())
        flags = int((d / "flags").read_text().strip(), 16)
        kind = int((d / "type").read_text().strip())
    except (OSError, ValueError) as exc:
        return f"{channel}: its state cannot be read from {d} ({exc})"
    if kind != ARPHRD_CAN:
        return f"{channel} is not a CAN interface (link type {kind}, not {ARPHRD_CAN})"
    problems = []
    if not flags & IFF_UP:
        problems.append("is down")
    if fd and mtu != CANFD_MTU:
        problems.append(f"has MTU {mtu}, not {CANFD_MTU} (CAN FD frames need it)")
    elif not fd and mtu < CAN_MTU:
        problems.append(f"has MTU {mtu}, below {CAN_MTU}")
    if problems:
        mtu_needed = CANFD_MTU if fd else CAN_MTU
        return f"{channel} {' and '.join(problems)}; fix: `ip link set {channel} mtu {mtu_needed} up`"
    try:
        operstate = (d / "operstate").read_text().strip()
    except OSError:
        operstate = "unknown"
    if operstate == "down":     # up, but no carrier: a real controller bus-off or not started
        return (f"{channel} is up but its link is down (operstate down): "
                f"`ip -details link show {channel}` shows the controller's state")
    return None


def listen(endpoints: Sequence[BusEndpoint], duration_s: float, *,
           fd: bool = True) -> dict[BusEndpoint, Counter]:
    """COB-ID -> count of the frames heard on each endpoint within ``duration_s``.

    Sends nothing.  Opens each bus with ``open_bus`` (udp_multicast stays
    host-local); a bus that cannot be opened raises its TransportError.
    socketcan and udp_multicast only (they have a file descriptor to wait on).
    """
    buses: dict[BusEndpoint, can.BusABC] = {}
    heard: dict[BusEndpoint, Counter] = {}
    try:
        for ep in endpoints:
            if ep not in buses:
                buses[ep] = open_bus(ep, fd=fd)
                heard[ep] = Counter()
        by_fd = {b.fileno(): (ep, b) for ep, b in buses.items()}
        deadline = time.monotonic() + duration_s
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                ready, _, _ = select.select(list(by_fd), [], [], remaining)
            except InterruptedError:
                continue
            for fd_ in ready:
                ep, b = by_fd[fd_]
                while (msg := b.recv(0.0)) is not None:
                    heard[ep][msg.arbitration_id] += 1
    finally:
        for b in buses.values():
            b.shutdown()
    return heard
