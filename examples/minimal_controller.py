"""A robot controller (bus master) for the emulated arm, in plain python-can, written from
docs/protocol.md alone: it uses none of robot-emu's modules.

It waits for the heartbeats of the seven joints and the plant, uploads each joint's
gains over SDO and commits them, starts the nodes (NMT START) and runs lockstep
cycles (SYNC k, COMMAND(k), then the seven STATUS(k)): axis 1 moves by --move-deg on
a cosine and holds. A joint that does not answer within --timeout-s makes it send
EMCY 0x8130 naming the joint, command HOLD for 100 cycles, then NMT STOP (exit 3).

    robot-emu launch --without robot-controller --port 47000 &
    python examples/minimal_controller.py --port 47000

No gravity model: COMMAND carries g = 0, so the arm sags a little under gravity.
"""
from __future__ import annotations

import argparse
import math
import struct
import sys
import time
from pathlib import Path

import can
import yaml

JOINTS = range(1, 8)
PLANT, CONTROLLER = 0x20, 0x10
NMT, SYNC, COMMAND = 0x000, 0x080, 0x200
EMCY, STATUS, SDO_RESPONSE, SDO_REQUEST, HEARTBEAT = 0x080, 0x180, 0x580, 0x600, 0x700
NMT_START, NMT_STOP = 0x01, 0x02
TRACK, HOLD = 1, 2                      # COMMAND mode
Q7_24, BUS_TORQUE = 2 ** 24, 100        # counts per rad, per N m (COMMAND)
SDO_DOWNLOAD_4, SDO_DOWNLOAD_1, SDO_OK, SDO_ABORT = 0x23, 0x2F, 0x60, 0x80
GAINS = ((1, "kp_nm_per_rad"), (2, "kd_nms_per_rad"), (3, "kt_nm_per_rad"), (4, "ks_nms_per_rad"))
HOME_DEG = (0.0, 30.0, 0.0, -60.0, 0.0, 45.0, 0.0)
DEFAULT_GAINS = Path(__file__).resolve().parents[1] / "robot_emu" / "data" / "lwr7_gains.yaml"


class Master:
    def __init__(self, bus: can.BusABC, timeout_s: float):
        self.bus = bus
        self.timeout_s = timeout_s
        self.next_heartbeat = 0.0

    def send(self, cob: int, data: bytes, fd: bool = False) -> None:
        self.bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False,
                                  is_fd=fd, bitrate_switch=fd))

    def receive(self, timeout_s: float) -> can.Message | None:
        now = time.monotonic()
        if now >= self.next_heartbeat:          # our heartbeat, every 100 ms: OPERATIONAL
            self.send(HEARTBEAT + CONTROLLER, bytes([5]))
            self.next_heartbeat = now + 0.1
        return self.bus.recv(timeout_s)

    def wait_for_nodes(self, nodes: set[int], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while nodes and time.monotonic() < deadline:
            msg = self.receive(0.05)
            if msg is not None and HEARTBEAT < msg.arbitration_id <= HEARTBEAT + 0x7F:
                nodes.discard(msg.arbitration_id - HEARTBEAT)
        if nodes:
            sys.exit(f"error: no heartbeat within {timeout_s:g} s from nodes "
                     f"{', '.join(hex(n) for n in sorted(nodes))}")

    def sdo_write(self, node: int, index: int, sub: int, payload: bytes, command: int) -> None:
        self.send(SDO_REQUEST + node, struct.pack("<BHB4s", command, index, sub, payload))
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            msg = self.receive(0.05)
            if msg is None or msg.arbitration_id != SDO_RESPONSE + node:
                continue
            answer, got_index, got_sub, data = struct.unpack("<BHB4s", bytes(msg.data))
            if (got_index, got_sub) != (index, sub):
                continue
            if answer == SDO_ABORT:
                sys.exit(f"error: joint {node} refused 0x{index:04X}:{sub}: abort "
                         f"0x{int.from_bytes(data, 'little'):08X}")
            if answer == SDO_OK:
                return
        sys.exit(f"error: joint {node} did not answer the SDO write of 0x{index:04X}:{sub}")

    def cycle(self, k: int, mode: int, q2d_rad, waiting_for: set[int]) -> set[int]:
        """SYNC(k), COMMAND(k); the joints whose STATUS(k) did not come in time."""
        self.send(SYNC, struct.pack("<I", k), fd=True)
        fields = []
        for q in q2d_rad:
            fields += [round(q * Q7_24), 0, 0]   # q2d (Q7.24), torque 0, velocity feed-forward 0
        self.send(COMMAND, struct.pack("<HBB" + "ihh" * 7 + "I", k & 0xFFFF, mode, 0x7F,
                                       *fields, 0), fd=True)
        missing = set(waiting_for)
        deadline = time.monotonic() + self.timeout_s
        while missing and time.monotonic() < deadline:
            msg = self.receive(0.05)
            if msg is None or not STATUS < msg.arbitration_id <= STATUS + 7:
                continue
            (cycle16,) = struct.unpack_from("<H", bytes(msg.data))
            if cycle16 == k & 0xFFFF:
                missing.discard(msg.arbitration_id - STATUS)
        return missing


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--interface", default="udp_multicast")
    ap.add_argument("--channel", default="239.74.163.2", help="robot bus (vcan0 on socketcan)")
    ap.add_argument("--port", type=int, default=43113, help="udp_multicast: robot bus port")
    ap.add_argument("--gains", default=str(DEFAULT_GAINS), help="gains file (robot-emu gains)")
    ap.add_argument("--move-deg", type=float, default=5.0, help="move of axis 1, degrees")
    ap.add_argument("--duration-s", type=float, default=1.0, help="cycles of 1 ms to run, in s")
    ap.add_argument("--timeout-s", type=float, default=1.0, help="wait for an answer this long")
    args = ap.parse_args(argv)
    gains = yaml.safe_load(Path(args.gains).read_text())["axes"]
    options = {"port": args.port, "hop_limit": 0} if args.interface == "udp_multicast" else {}
    with can.Bus(interface=args.interface, channel=args.channel, fd=True, **options) as bus:
        m = Master(bus, args.timeout_s)
        m.wait_for_nodes(set(JOINTS) | {PLANT}, 30.0)
        for a in JOINTS:
            for sub, name in GAINS:
                m.sdo_write(a, 0x2000, sub, struct.pack("<f", gains[a - 1][name]), SDO_DOWNLOAD_4)
            m.sdo_write(a, 0x2001, 0, bytes([1, 0, 0, 0]), SDO_DOWNLOAD_1)    # commit
        m.send(NMT, bytes([NMT_START, 0]))
        home = [math.radians(d) for d in HOME_DEG]
        n = int(round(args.duration_s / 1e-3))
        for k in range(n):
            q2d = list(home)
            s = min(1.0, k / (0.6 * n))                      # cosine move over 60 % of the run
            q2d[0] += math.radians(args.move_deg) * (1 - math.cos(math.pi * s)) / 2
            missing = m.cycle(k, TRACK, q2d, set(JOINTS))
            if missing:
                joint = min(missing)
                m.send(EMCY + CONTROLLER, struct.pack("<HBBHH", 0x8130, 0x11, 5, k & 0xFFFF, joint))
                print(f"joint {joint} did not answer cycle {k}: hold, then stop", file=sys.stderr)
                for j in range(k + 1, k + 101):
                    m.cycle(j, HOLD, q2d, set(JOINTS) - missing)
                m.send(NMT, bytes([NMT_STOP, 0]))
                return 3
        m.send(NMT, bytes([NMT_STOP, 0]))
    print(f"{n} cycles: axis 1 moved by {args.move_deg:g} deg", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
