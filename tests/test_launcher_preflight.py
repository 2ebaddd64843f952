"""Before a launch starts its nine processes it checks the buses it will use:
another run on the same udp port, a port held by a foreign socket, a SocketCAN
interface that is missing, down or not CAN FD.  Each is refused with one
`error:` line (exit 2) that names the bus and what to do."""
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest

from conftest import processes_mentioning, random_udp_port

from robot_bus.transport import (TransportError, bus_config, open_bus,
                                 socketcan_interface_problem)
from robot_emu.config import ConfigError
from robot_emu.launcher import NODE_NAMES, preflight

ROOT = Path(__file__).resolve().parents[1]






def robot_emu(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "robot_emu", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def held_port(port: int) -> socket.socket:
    """A plain UDP socket on 0.0.0.0:port without SO_REUSEADDR (a foreign program)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("0.0.0.0", port))
    return s


class Running:
    """`robot-emu launch --hold` in the background, its stderr read as it comes."""

    def __init__(self, port: int, out: Path):
        self.out = out
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "robot_emu", "launch", "--interface", "udp_multicast",
             "--port", str(port), "--hold", "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        self.lines: list[str] = []
        self.stdout = ""
        self._err = threading.Thread(target=self._read_err, daemon=True)
        self._err.start()

    def _read_err(self):
        for line in self.proc.stderr:
            self.lines.append(line)

    def wait_for_cycles(self, timeout_s=180):
        deadline = time.monotonic() + timeout_s
        while not any(line.startswith("cycle") for line in self.lines):
            assert self.proc.poll() is None, "".join(self.lines)
            assert time.monotonic() < deadline, "no progress:\n" + "".join(self.lines)
            time.sleep(0.1)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        self.stdout = self.proc.stdout.read()
        self.proc.wait(timeout=60)
        self._err.join(timeout=10)
        return self.proc.returncode


def test_a_second_launch_on_the_port_of_a_running_one_is_refused_at_once(tmp_path):
    port = random_udp_port()
    first = Running(port, tmp_path / "first")
    try:
        first.wait_for_cycles()
        t0 = time.monotonic()
        r = robot_emu("launch", "--interface", "udp_multicast", "--port", port,
                      "--duration-s", "0.3", "--out", tmp_path / "second")
        wall = time.monotonic() - t0
        errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
        assert r.returncode == 2, r.stderr
        assert len(errors) == 1 and errors[0] == r.stderr.splitlines()[-1], r.stderr
        msg = errors[0]
        assert f"udp port {port} (robot bus" in msg, msg
        assert "HEARTBEAT of joint-" in msg or "SYNC of robot-controller" in msg, msg
        assert "another robot-emu run is using it; pick another --port" in msg, msg
        assert wall < 30, wall                     # the interpreter's start and 0.3 s of listening
        assert not (tmp_path / "second" / "logs").exists()   # no node was started
        assert processes_mentioning(str(tmp_path / "second")) == []
        # beside a partial launch (--only / --without) the frames are the user's own nodes
        bus = bus_config("udp_multicast", robot_port=port, environ={})
        notes = preflight(bus, [n for n in NODE_NAMES if n != "joint-3"])
        assert len(notes) == 2 and "HEARTBEAT of robot-controller, plant, joint-" in notes[0], notes
        assert f"udp port {port + 1} (plant bus" in notes[1] and "SENSORS of plant" in notes[1]
        assert "expected beside a partial launch" in notes[0]
    finally:
        code = first.stop()
    assert code == 130, "".join(first.lines)       # the running one was not disturbed
    assert "node " in first.stdout and "joint-7" in first.stdout


def test_a_port_held_by_a_foreign_socket_is_refused_with_the_os_error(tmp_path):
    port = random_udp_port()
    with held_port(port):
        # what python-can does: CanInitializationError("could not create or configure
        # socket"), the EADDRINUSE only as its __cause__; open_bus names the cause
        with pytest.raises(TransportError, match="Address already in use") as info:
            open_bus(bus_config("udp_multicast", robot_port=port, environ={}).robot)
        assert info.value.os_error.errno == 98
        t0 = time.monotonic()
        r = robot_emu("launch", "--interface", "udp_multicast", "--port", port,
                      "--duration-s", "0.3", "--out", tmp_path / "run")
        wall = time.monotonic() - t0
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert lines[-1].startswith("error: ") and sum(ln.startswith("error:") for ln in lines) == 1
    msg = lines[-1]
    assert f"udp port {port} (robot bus" in msg and "cannot be opened" in msg, msg
    assert "[Errno 98] Address already in use" in msg and "SO_REUSEADDR" in msg, msg
    assert "pick another --port" in msg, msg
    assert "not properly shut down" not in r.stderr     # python-can's half-built bus, quieted
    assert wall < 30, wall
    assert processes_mentioning(str(tmp_path / "run")) == []


def test_the_plant_port_is_checked_too_and_a_free_bus_costs_about_the_listen_time():
    port = random_udp_port()
    bus = bus_config("udp_multicast", robot_port=port, environ={})
    t0 = time.monotonic()
    assert preflight(bus) == []
    assert time.monotonic() - t0 < 1.0
    with held_port(port + 1):
        with pytest.raises(ConfigError) as info:
            preflight(bus)
    msg = str(info.value)
    assert f"udp port {port + 1} (plant bus = --port + 1" in msg and "Address already in use" in msg


# --- socketcan: the interfaces, from sysfs (this kernel has no SocketCAN) ----------------

def fake_interface(sysfs: Path, name: str, *, mtu=72, up=True, kind=280, operstate="unknown"):
    d = sysfs / name
    d.mkdir(parents=True)
    (d / "mtu").write_text(f"{mtu}\n")
    (d / "flags").write_text(f"0x{0x40081 if up else 0x80:x}\n")
    (d / "type").write_text(f"{kind}\n")
    (d / "operstate").write_text(f"{operstate if up else 'down'}\n")


def test_socketcan_interfaces_must_exist_be_up_and_have_the_can_fd_mtu(tmp_path):
    fake_interface(tmp_path, "vcan0")
    fake_interface(tmp_path, "vcan1", up=False)
    fake_interface(tmp_path, "vcan2", mtu=16)
    fake_interface(tmp_path, "eth9", mtu=1500, kind=1)
    fake_interface(tmp_path, "can0", operstate="down")
    assert socketcan_interface_problem("vcan0", sysfs=tmp_path) is None
    missing = socketcan_interface_problem("vcan7", sysfs=tmp_path)
    assert "vcan7 does not exist" in missing and "ip link add dev vcan7 type vcan" in missing
    down = socketcan_interface_problem("vcan1", sysfs=tmp_path)
    assert "vcan1 is down" in down and "`ip link set vcan1 mtu 72 up`" in down
    classic = socketcan_interface_problem("vcan2", sysfs=tmp_path)
    assert "MTU 16, not 72" in classic and "`ip link set vcan2 mtu 72 up`" in classic
    assert "not a CAN interface" in socketcan_interface_problem("eth9", sysfs=tmp_path)
    assert "operstate down" in socketcan_interface_problem("can0", sysfs=tmp_path)


def test_preflight_refuses_a_socketcan_bus_naming_the_interface_and_the_fix(tmp_path,
                                                                             monkeypatch):
    import robot_emu.launcher as launcher
    heard = {}

    def fake_listen(endpoints, duration_s, fd=True):
        heard["endpoints"] = list(endpoints)
        return {ep: Counter() for ep in endpoints}
    monkeypatch.setattr(launcher, "listen", fake_listen)
    bus = bus_config("socketcan", environ={})
    fake_interface(tmp_path, "vcan0")
    fake_interface(tmp_path, "vcan1", mtu=16)
    with pytest.raises(ConfigError) as info:
        preflight(bus, sysfs=tmp_path, socketcan_kernel=lambda: None)
    msg = str(info.value)
    assert msg.startswith("plant bus: vcan1 has MTU 16") and "ip link set vcan1 mtu 72 up" in msg
    assert "endpoints" not in heard                     # refused before listening
    (tmp_path / "vcan1" / "mtu").write_text("72\n")
    assert preflight(bus, sysfs=tmp_path, socketcan_kernel=lambda: None) == []
    assert [ep.channel for ep in heard["endpoints"]] == ["vcan0", "vcan1"]
    # a frame on vcan0: another run
    monkeypatch.setattr(launcher, "listen", lambda eps, s, fd=True: {
        ep: Counter({0x703: 2} if ep.channel == "vcan0" else {}) for ep in eps})
    with pytest.raises(ConfigError, match=r"vcan0 \(robot bus\) is in use: .*HEARTBEAT of "
                                          r"joint-3 \(2\).*--channel"):
        preflight(bus, sysfs=tmp_path, socketcan_kernel=lambda: None)


def test_launch_on_socketcan_without_socketcan_in_the_kernel_says_so():
    r = robot_emu("launch", "--interface", "socketcan", "--duration-s", "0.1")
    if "no SocketCAN" not in r.stderr:
        pytest.skip("this kernel has SocketCAN: " + r.stderr[-300:])
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("error: this kernel has no SocketCAN")


def test_a_partial_launch_says_what_the_missing_node_must_send_and_where():
    from robot_emu.launcher import external_nodes, select_nodes
    bus = bus_config("udp_multicast", robot_port=46000)
    (line,) = external_nodes(bus, select_nodes(None, "joint-3"), 30.0)
    assert line.startswith("waiting for joint-3 (node 0x03, not started here): it sends ")
    robot, plant = line.split("; on ")[0], line.split("; on ")[1]
    assert "udp port 46000 (robot bus, group 239.74.163.2)" in robot
    for frame in ("EMCY 0x083", "STATUS 0x183", "SDO_RESPONSE 0x583", "HEARTBEAT 0x703"):
        assert frame in robot
    assert plant.startswith("udp port 46001 (plant bus = --port + 1") and "MOTOR_TORQUE 0x303" in plant
    assert "waits 30 s for its boot-up heartbeat" in line
    (master,) = external_nodes(bus, select_nodes(None, "robot-controller"), 30.0)
    assert master.startswith("waiting for robot-controller (node 0x10")
    assert all(f in master for f in ("NMT 0x000", "SYNC 0x080", "COMMAND 0x200",
                                     "SDO_REQUEST 0x601", "SDO_REQUEST 0x607"))
    assert external_nodes(bus, select_nodes(None, None), 30.0) == []
