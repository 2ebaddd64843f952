"""Kernel-side CAN ID filters on udp_multicast: a node's socket receives only the
frames it subscribed to (read raw off the socket and unpacked by msgpack, so
python-can's own software filter plays no part), while a plain python-can bus
on the same group still receives every frame, and datagrams that are not
python-can's reach the node to be counted."""
import os
import select
import socket
import time

import can
import msgpack
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from conftest import random_udp_port

from robot_bus import compat
from robot_bus import protocol as p
from robot_bus import transport, udp_datagram
from robot_bus.transport import bus_config, open_bus
from robot_emu.wiring import open_node_buses


def raw_datagrams(bus, wait_s: float = 0.3) -> list[bytes]:
    """Everything queued on the bus's own socket, below python-can."""
    sock = bus._multicast._socket
    out, deadline = [], time.monotonic() + wait_s
    while (left := deadline - time.monotonic()) > 0 and select.select([sock], [], [], left)[0]:
        out.append(sock.recv(65536))
    return out


def send_every_standard_id(bus, listener=None) -> set[int]:
    """0x000..0x7FF once each; the IDs ``listener`` received meanwhile (drained between
    batches, so a plain socket's default buffer does not overflow)."""
    heard = set()
    for batch in range(0, 0x800, 128):
        for can_id in range(batch, batch + 128):
            bus.send(can.Message(arbitration_id=can_id, data=bytes([can_id & 0xFF]) * 8,
                                 is_extended_id=False, is_fd=False))
        while listener is not None and (m := listener.recv(0.05)) is not None:
            heard.add(m.arbitration_id)
    return heard


@pytest.fixture
def cfg():
    return bus_config("udp_multicast", robot_port=random_udp_port(), environ={})


class _Joint:
    """The subscriptions of joint 3, as JointDspNode states them."""

    def subscriptions(self):
        from joint_dsp.node import JointDspNode
        return JointDspNode.subscriptions(self)

    axis = 3
    node_id = 3


def test_a_joints_socket_receives_only_its_ids_and_a_plain_bus_receives_all(cfg):
    joint = _Joint()
    buses = open_node_buses(joint, cfg)
    plain = can.Bus(interface="udp_multicast", channel=cfg.robot.channel, port=cfg.robot.port,
                    hop_limit=0, fd=True)
    sender = open_bus(cfg.robot)
    try:
        seen = send_every_standard_id(sender, listener=plain)
        ids = [msgpack.unpackb(d)["arbitration_id"] for d in raw_datagrams(buses["robot"])]
        assert sorted(ids) == sorted(joint.subscriptions()["robot"])
        assert sorted(ids) == [p.NMT_ID, p.COMMAND_ID, p.SDO_REQUEST_BASE + 3]
        assert seen == set(range(0x800))
        # the plant bus socket of the joint holds nothing of the robot bus
        assert raw_datagrams(buses["plant"], 0.05) == []
    finally:
        for b in {*buses.values(), plain, sender}:
            b.shutdown()


def test_the_filter_passes_frames_of_every_id_encoding_it_subscribed(cfg):
    ids = [0x00, 0x05, 0x7F, 0x80, 0xFF, 0x100, 0x181, 0x7FF]
    rx = open_bus(cfg.robot, filters=ids)
    sender = open_bus(cfg.robot)
    try:
        send_every_standard_id(sender)
        got = [msgpack.unpackb(d)["arbitration_id"] for d in raw_datagrams(rx)]
        assert got == ids          # in send order, each once
        # what python-can makes of them: the same frames, data intact
        sender.send(can.Message(arbitration_id=0x181, data=bytes(range(48)), is_fd=True,
                                bitrate_switch=True, is_extended_id=False))
        m = rx.recv(1.0)
        assert (m.arbitration_id, bytes(m.data), m.is_fd) == (0x181, bytes(range(48)), True)
    finally:
        rx.shutdown()
        sender.shutdown()


def test_datagrams_that_are_not_python_cans_reach_the_node_to_be_counted(cfg):
    rx = open_bus(cfg.robot, filters=[p.COMMAND_ID])
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    frame = udp_datagram.datagram_layout()
    dropped = pack_message(can.Message(timestamp=1.0, arbitration_id=0x123, data=b"x",
                                       is_extended_id=False))
    foreign = [
        b"",                                                      # empty
        b"\x8b\xa9timestamp",                                     # cut inside the prefix
        dropped[:frame.id_offset + 1],                            # cut after the ID's marker
        msgpack.packb({"timestamp": 1, "arbitration_id": 0x123}),  # an int timestamp
        msgpack.packb({"arbitration_id": 0x123, "timestamp": 1.0}),  # keys in another order
        msgpack.packb({"timestamp": 1.0, "arbitration_id": 0x12345678,
                       "is_extended_id": True}),                  # a 29-bit ID: Python decides
        bytes(range(200)),                                        # noise
    ]
    try:
        for d in [*foreign, dropped]:
            tx.sendto(d, (cfg.robot.channel, cfg.robot.port))
        assert sorted(raw_datagrams(rx)) == sorted(foreign)
    finally:
        tx.close()
        rx.shutdown()


def test_a_python_can_whose_datagram_is_unknown_gets_no_filter_and_one_warning(cfg, monkeypatch,
                                                                              capsys):
    monkeypatch.setitem(compat.SUPPORTED, "python-can", ((0, 1), (0, 2)))
    monkeypatch.setattr(transport, "_filter_warned", set())
    buses = [open_bus(cfg.robot, filters=[p.COMMAND_ID]) for _ in range(2)]
    sender = open_bus(cfg.robot)
    try:
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("warning: udp_multicast 239.74.163.2:"), err
        assert f"python-can {can.__version__} is outside" in err[0]
        sender.send(can.Message(arbitration_id=0x181, data=b"\x00", is_extended_id=False))
        # unfiltered socket, python-can's software filter still drops the foreign ID
        assert len(raw_datagrams(buses[0])) == 1
        assert buses[1].recv(0.1) is None
    finally:
        for b in [*buses, sender]:
            b.shutdown()


def test_the_filter_program_is_classic_bpf_the_kernel_takes_for_many_ids():
    layout = udp_datagram.datagram_layout()
    many = list(range(0x700, 0x700 + udp_datagram.MAX_FILTER_IDS))
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert udp_datagram.attach_to_socket(s, many, layout) == len(
            udp_datagram.build_program(many, layout))
    finally:
        s.close()
    with pytest.raises(udp_datagram.FilterUnavailable, match="more than one filter holds"):
        udp_datagram.build_program(range(udp_datagram.MAX_FILTER_IDS + 1), layout)


# --- the fast path: python-can's datagrams without a can.Message per frame ----------------

FD_LENGTHS = (0, 1, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def test_the_fast_path_packs_exactly_what_python_can_packs(cfg):
    bus = open_bus(cfg.robot)
    try:
        port = udp_datagram.FastUdpPort(bus, fd=True)
        for can_id in (0, 0x7F, 0x80, 0xFF, 0x100, 0x181, 0x7FF):
            for n in FD_LENGTHS:
                for fd in ((False, True) if n <= 8 else (True,)):
                    data = bytes((can_id + i) & 0xFF for i in range(n))
                    msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False,
                                      is_fd=fd, bitrate_switch=fd)
                    assert port.pack(can_id, data, fd) == pack_message(msg)
                    other = bytes(reversed(data))     # the cached head and tail, new data
                    msg.data = bytearray(other)
                    assert port.pack(can_id, other, fd) == pack_message(msg)
    finally:
        bus.shutdown()


def hostile_datagrams() -> list[bytes]:
    """Datagrams python-can's own unpacker accepts, drops or refuses."""
    base = {"timestamp": 1.0, "arbitration_id": 0x080, "is_extended_id": False,
            "is_remote_frame": False, "is_error_frame": False, "channel": None, "dlc": 1,
            "data": b"\x05", "is_fd": False, "bitrate_switch": False,
            "error_state_indicator": False}
    variants = [{}, {"arbitration_id": 0x800}, {"arbitration_id": -1},
                {"arbitration_id": 0x080, "is_extended_id": True},
                {"is_remote_frame": True, "data": b"", "dlc": 0}, {"is_error_frame": True},
                {"dlc": 2}, {"data": bytes(9), "dlc": 9}, {"is_fd": True, "data": bytes(12), "dlc": 12},
                {"is_fd": True, "data": bytes(65), "dlc": 65}, {"bitrate_switch": True},
                {"is_fd": True, "error_state_indicator": True}, {"timestamp": -5.0},
                {"channel": "x"}, {"arbitration_id": 1.5}, {"arbitration_id": True},
                {"data": "text"}, {"dlc": None}, {"is_fd": 1}, {"surplus": 1}]
    out = [msgpack.packb({**base, **v}, use_bin_type=True) for v in variants]
    less = dict(base)
    del less["channel"]
    out += [msgpack.packb(less, use_bin_type=True), msgpack.packb([1, 2, 3]), b"\xc1", b"",
            msgpack.packb({**base, "is_fd": True, "data": bytes(8), "dlc": 8})[:-3]]
    return out


def test_the_sliced_reading_of_a_datagram_agrees_with_msgpack_on_every_mutation():
    """The fast path reads python-can's own datagrams by slicing; on every one-byte change,
    truncation and extension of such datagrams it either declines (msgpack then decides)
    or returns exactly what msgpack's dict, judged as before, gives."""
    import random
    rng = random.Random(7)
    plain = udp_datagram.FastUdpPort._plain
    seeds = []
    for can_id in (0, 0x7F, 0x80, 0xFF, 0x100, 0x7FF):
        for n, fd in ((0, False), (8, False), (3, True), (16, True), (64, True)):
            msg = can.Message(timestamp=rng.random(), arbitration_id=can_id,
                              data=bytes(rng.randrange(256) for _ in range(n)),
                              is_extended_id=False, is_fd=fd, bitrate_switch=fd and n > 8)
            seeds.append(pack_message(msg))
    accepted = declined = 0
    for raw in seeds:
        assert udp_datagram._canonical(raw) is not None, raw.hex()
        variants = [raw[:i] for i in range(len(raw))] + [raw + b"\x00", raw + raw[-1:]]
        for i in range(len(raw)):
            for value in {0x00, 0x7F, 0x80, 0xC0, 0xC2, 0xC3, 0xCC, 0xCD, 0xFF,
                          raw[i] ^ 1, rng.randrange(256)}:
                variants.append(raw[:i] + bytes([value]) + raw[i + 1:])
        for v in variants:
            fast = udp_datagram._canonical(v)
            try:
                d = msgpack.unpackb(v, raw=False)
            except Exception:      # noqa: BLE001
                d = None
            slow = plain(d) if type(d) is dict else None
            if fast is None:
                declined += 1
            else:
                accepted += 1
                assert fast == slow, v.hex()
    assert accepted > 100 and declined > 1000       # both branches were exercised


@pytest.mark.parametrize("fd", [True, False])
@pytest.mark.parametrize("ids", [None, [0x080]])
def test_the_fast_path_accepts_drops_and_refuses_what_python_can_does(cfg, fd, ids):
    """Each datagram goes to a python-can bus and to the fast port: what python-can returns
    (a frame, nothing, or 'could not unpack') is what the port returns or counts."""
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    ref = can.Bus(interface="udp_multicast", channel=cfg.robot.channel, port=cfg.robot.port,
                  hop_limit=0, fd=fd,
                  can_filters=None if ids is None else [{"can_id": i, "can_mask": 0x7FF,
                                                          "extended": False} for i in ids])
    fast_bus = open_bus(cfg.robot, fd=fd)      # no kernel filter: the port's own decision
    port = udp_datagram.FastUdpPort(fast_bus, fd=fd, ids=ids)
    try:
        for d in hostile_datagrams():
            tx.sendto(d, (cfg.robot.channel, cfg.robot.port))
            time.sleep(0.01)
            try:
                m = ref.recv(0.0)
                want = [] if m is None else [(m.arbitration_id, bytes(m.data), not (
                    m.is_error_frame or m.is_remote_frame or m.is_extended_id))]
                refused = 0
            except can.CanOperationError:
                want, refused = [], 1
            except TypeError:        # python-can's filter on a float ID: a crash there,
                want, refused = [], None   # dropped here
            before = port.undecodable
            got = [(i, dd, bool(s)) for i, dd, s in port.receive()]
            if refused is None:
                assert got == [], d
                continue
            assert (got, port.undecodable - before) == (want, refused), d
    finally:
        tx.close()
        ref.shutdown()
        fast_bus.shutdown()


def test_the_receive_buffer_granted_is_reported_as_the_kernel_caps_it(cfg, monkeypatch):
    """SO_RCVBUF is capped at net.core.rmem_max without CAP_NET_ADMIN, silently: the size
    returned is what the kernel granted (the recorder warns when it is less than asked)."""
    from pathlib import Path
    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    bus = open_bus(cfg.robot)
    try:
        if hasattr(socket, "SO_RCVBUFFORCE") and os.geteuid() == 0:
            assert transport.enlarge_receive_buffer(bus, 3 * rmem_max) == 3 * rmem_max
        monkeypatch.delattr(socket, "SO_RCVBUFFORCE", raising=False)   # as an unprivileged user
        assert transport.enlarge_receive_buffer(bus, 3 * rmem_max) == rmem_max
        assert transport.enlarge_receive_buffer(bus, rmem_max // 2) == rmem_max // 2
    finally:
        bus.shutdown()


def test_a_node_on_udp_multicast_never_sees_its_own_frames_but_sees_a_peers(cfg):
    """udp_multicast loops every datagram back to its sender; the runner keeps a node's
    own frames from it (as SocketCAN does), so a second master sending the same COB-IDs
    is what the node sees, and only that."""
    import threading

    from robot_bus.node import Node, run_node

    class Listener(Node):
        name = "listener"

        def __init__(self):
            super().__init__(heartbeat_period_s=1e9)
            self.seen = []

        def subscriptions(self):
            return {"robot": None, "plant": None}

        def start(self, now_ns):
            for k in range(5):                       # our own SYNCs, twice each
                self.send("robot", p.SYNC_ID, p.encode_sync(k), fd=True)
                self.send("robot", p.SYNC_ID, p.encode_sync(k), fd=True)

        def on_frame(self, role, arbitration_id, data, now_ns):
            self.seen.append((arbitration_id, bytes(data)))
            if data == p.encode_sync(99):
                self.done = True

    node = Listener()
    buses = open_node_buses(node, cfg)
    peer = can.Bus(interface="udp_multicast", channel=cfg.robot.channel, port=cfg.robot.port,
                   hop_limit=0, fd=True)
    try:
        runner = threading.Thread(target=run_node, args=(node, buses),
                                  kwargs={"handle_signals": False}, daemon=True)
        runner.start()
        time.sleep(0.3)
        for k in (3, 99):                            # a peer's SYNC 3 looks like one of ours
            peer.send(can.Message(arbitration_id=p.SYNC_ID, data=p.encode_sync(k),
                                  is_extended_id=False, is_fd=True, bitrate_switch=True))
            time.sleep(0.05)
        runner.join(5.0)
        assert not runner.is_alive()
        # ten SYNCs and a heartbeat went out and came back; none of them reached the node
        assert node.counters.frames_sent == 11
        assert node.seen == [(p.SYNC_ID, p.encode_sync(3)), (p.SYNC_ID, p.encode_sync(99))]
    finally:
        peer.shutdown()
        for b in set(buses.values()):
            b.shutdown()


@pytest.mark.parametrize("path", ["fast", "python-can"])
def test_frames_that_can_wait_for_the_deadline_are_read_there_with_their_arrival_time(
        cfg, path, monkeypatch):
    """A node whose frames wait for its deadline (the real-time controller) is not woken
    by each one: it reads them in the spin before the deadline, and each is handed over
    with the kernel's receive stamp on the monotonic clock, not the time it was read;
    through python-can (as on socketcan) the stamp is its Message.timestamp."""
    import threading

    import robot_bus.node
    from robot_bus.node import Node, run_node
    if path == "python-can":
        monkeypatch.setattr(robot_bus.node, "_fast_ports", lambda *a: {})

    class Waiter(Node):
        name = "waiter"

        def __init__(self):
            super().__init__(heartbeat_period_s=0)
            self.seen = []
            self.deadline = None

        def subscriptions(self):
            return {"robot": [p.SYNC_ID], "plant": []}

        def start(self, now_ns):
            self.deadline = now_ns + 400_000_000

        def next_deadline_ns(self):
            return self.deadline

        def frames_wait_for_deadline(self):
            return True

        def on_frame(self, role, arbitration_id, data, now_ns):
            self.seen.append((p.decode_sync(data), now_ns, time.monotonic_ns()))

        def on_timer(self, now_ns):
            self.done = True

    node = Waiter()
    buses = open_node_buses(node, cfg)
    peer = can.Bus(interface="udp_multicast", channel=cfg.robot.channel, port=cfg.robot.port,
                   hop_limit=0, fd=True)
    sent = []
    try:
        runner = threading.Thread(target=run_node, args=(node, buses),
                                  kwargs={"handle_signals": False, "spin_s": 0.002},
                                  daemon=True)
        runner.start()
        time.sleep(0.1)
        for k in (1, 2):
            peer.send(can.Message(arbitration_id=p.SYNC_ID, data=p.encode_sync(k),
                                  is_extended_id=False, is_fd=True, bitrate_switch=True))
            sent.append(time.monotonic_ns())
            time.sleep(0.05)
        runner.join(5.0)
        assert not runner.is_alive()
        assert [k for k, _at, _read in node.seen] == [1, 2]
        for (_k, at, read), sent_ns in zip(node.seen, sent):
            assert read >= node.deadline - 2_000_000 - 1_000_000     # read in the spin
            assert sent_ns - 5_000_000 <= at <= sent_ns + 5_000_000  # stamped on arrival
            assert read - at > 100_000_000                           # long before it was read
    finally:
        peer.shutdown()
        for bus in set(buses.values()):
            bus.shutdown()
