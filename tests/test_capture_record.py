"""Recording: `robot-emu launch --record`, `robot-emu record`, and what a capture
keeps when its recorder is stopped cleanly or killed."""
from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Message

from robot_bus import protocol as p
from robot_bus.capture import META_CAPTURE, META_RECORDER
from robot_bus.capture.reader import Capture
from robot_bus.transport import bus_config, open_bus

ROOT = Path(__file__).resolve().parents[1]


def unique_port() -> int:
    return random.Random(time.time_ns()).randrange(40000, 60000, 2)


def robot_emu(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "robot_emu", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def test_launch_record_captures_every_frame_of_every_cycle_and_describes_itself(tmp_path):
    out, cap_path = tmp_path / "run", tmp_path / "run.mcap"
    r = robot_emu("launch", "--interface", "udp_multicast", "--port", str(unique_port()),
                  "--duration-s", "0.3", "--out", str(out), "--quiet", "--record", str(cap_path))
    assert r.returncode == 0, r.stderr
    assert "recorded" in r.stderr and "interface drops" in r.stderr
    cap = Capture(cap_path)
    assert not cap.truncated
    n_cycles = 300
    # every cycle: SYNC, COMMAND, 7 STATUS on the robot bus; 7 SENSORS, 7 MOTOR_TORQUE on the plant bus
    per_cycle: dict[tuple, Counter] = defaultdict(Counter)
    sensors_q2 = np.full((n_cycles, 7), np.nan)
    for f in cap.frames():
        kind, value = p.decode(f.arbitration_id, f.data)
        if kind.name == "SYNC":
            per_cycle[f.channel, value & 0xFFFF]["SYNC"] += 1
        elif kind.name in ("COMMAND", "STATUS", "SENSORS", "MOTOR_TORQUE"):
            per_cycle[f.channel, value.cycle16][kind.name] += 1
            assert f.is_fd and f.bitrate_switch, f
        if kind.name == "SENSORS" and value.cycle16 < n_cycles:
            sensors_q2[value.cycle16, kind.node_id - 1] = value.q2_rad
    for k in range(n_cycles):
        assert per_cycle["robot_bus", k] == Counter(SYNC=1, COMMAND=1, STATUS=7), k
        # after the last cycle, NMT STOP: each joint brakes with one more MOTOR_TORQUE
        extra = 7 * (k == n_cycles - 1)
        assert per_cycle["plant_bus", k] == Counter(SENSORS=7, MOTOR_TORQUE=7 + extra), k
    # the frames say what the joints measured: the joints' own trace, bit for bit
    trace = np.load(out / "trace.npz")
    np.testing.assert_array_equal(sensors_q2, trace["q2_meas_rad"][:n_cycles])
    # self-describing: the run configuration the nodes ran, versions, channels, counters
    assert cap.attachment("run_config.json") == (out / "logs" / "run_config.json").read_bytes()
    assert cap.attachment("robot_bus.dbc") == (ROOT / "robot_bus" / "data" / "robot_bus.dbc").read_bytes()
    # the setup itself, not only its file names (the shipped lwr7 and its gains here)
    for name, path in (("robot_model.urdf", "robot_model/data/lwr7.urdf"),
                       ("drives.yaml", "robot_model/data/lwr7_drives.yaml"),
                       ("gains.yaml", "robot_emu/data/lwr7_gains.yaml")):
        assert cap.attachment(name) == (ROOT / path).read_bytes(), name
    meta = cap.metadata
    assert meta[META_CAPTURE]["protocol_version"] == p.PROTOCOL_VERSION
    channels = json.loads(meta[META_CAPTURE]["channels"])
    assert channels["robot_bus"]["role"] == "robot" and channels["plant_bus"]["interface"] == "udp_multicast"
    rec = meta[META_RECORDER]
    assert json.loads(rec["interface_drops"]) == {"robot_bus": 0, "plant_bus": 0}
    assert sum(json.loads(rec["frames"]).values()) == sum(
        n for t, (_, n) in cap.topic_counts().items() if "_can_bus" in t)


class Sender:
    """Frames onto a udp_multicast bus (hop_limit=0) from the test process."""

    def __init__(self, port: int):
        self.bus = open_bus(bus_config("udp_multicast", robot_port=port).robot)
        self.sent = 0

    def send(self, n: int, spacing_s: float = 0.0005) -> None:
        import can
        for _ in range(n):
            cycle = self.sent
            self.bus.send(can.Message(arbitration_id=p.SYNC_ID, data=p.encode_sync(cycle),
                                      is_fd=True, bitrate_switch=True, is_extended_id=False))
            self.sent += 1
            time.sleep(spacing_s)

    def close(self):
        self.bus.shutdown()


def start_recorder(path: Path, port: int, *extra: str) -> subprocess.Popen:
    ready = path.with_suffix(".ready")
    proc = subprocess.Popen([sys.executable, "-m", "robot_emu", "record", str(path),
                             "--interface", "udp_multicast", "--port", str(port), "--buses",
                             "robot", "--ready-file", str(ready), "--json", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    deadline = time.monotonic() + 60
    while not ready.exists():
        assert proc.poll() is None, proc.communicate()[1]
        assert time.monotonic() < deadline, "recorder not ready"
        time.sleep(0.02)
    return proc


def sync_cycles(path: Path) -> list[int]:
    return [p.decode_sync(f.data) for f in Capture(path).frames() if f.arbitration_id == p.SYNC_ID]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_recording_stopped_by_ctrl_c_or_sigterm_is_complete(tmp_path, sig):
    port = unique_port()
    path = tmp_path / "r.mcap"
    proc = start_recorder(path, port)
    sender = Sender(port)
    try:
        sender.send(2000, spacing_s=0.0002)
        time.sleep(0.5)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        sender.close()
    assert proc.returncode == 0, err
    report = json.loads(out.strip().splitlines()[-1])
    assert report["stopped_by"] == sig.name and report["frames"] == {"robot_bus": 2000}, (report, err)
    with open(path, "rb") as f:                 # the index is there: the seeking reader uses it
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.channel_message_counts
    cycles = sync_cycles(path)
    assert cycles == list(range(2000)), (len(cycles), err)
    assert "recorded 2000 frames" in err, err


def test_a_killed_recorder_loses_at_most_its_open_chunk(tmp_path):
    """SIGKILL: what was older than --flush-interval-s is on disk and reads back."""
    port = unique_port()
    path = tmp_path / "k.mcap"
    proc = start_recorder(path, port, "--flush-interval-s", "0.2", "--chunk-size-kib", "64")
    sender = Sender(port)
    try:
        sender.send(1500, spacing_s=0.0002)
        time.sleep(1.0)                 # > flush interval + one select timeout: all on disk
        sender.send(300, spacing_s=0.0)  # these may sit in the open chunk
        proc.kill()
        proc.communicate(timeout=30)
    finally:
        sender.close()
    assert proc.returncode == -signal.SIGKILL
    # the mcap library itself reads the records up to the cut
    n_messages = 0
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                n_messages += isinstance(record, Message)
        except Exception:
            pass
    cap = Capture(path)
    assert cap.truncated
    cycles = sync_cycles(path)
    assert cycles[:1500] == list(range(1500))       # nothing before the last chunk is lost
    assert cycles == list(range(len(cycles)))       # and what is there is a clean prefix
    assert n_messages >= 1500


def test_rotation_by_size_gives_files_that_each_read_back(tmp_path):
    port = unique_port()
    path = tmp_path / "rot.mcap"
    proc = start_recorder(path, port, "--chunk-size-kib", "4", "--rotate-size-mib", "0.02",
                          "--compression", "none", "--no-decode")
    sender = Sender(port)
    try:
        sender.send(3000, spacing_s=0.0001)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        sender.close()
    assert proc.returncode == 0, err
    files = json.loads(out.strip().splitlines()[-1])["files"]
    assert len(files) >= 3 and files[0].endswith("rot_000.mcap")
    total = 0
    for f in files:
        c = Capture(f)
        assert not c.truncated and META_CAPTURE in c.metadata
        total += sum(1 for _ in c.frames())
    assert total == 3000
    assert sync_cycles(path) == list(range(3000))     # the set by its base name


def test_record_refuses_bad_requests_with_a_clear_error(tmp_path):
    existing = tmp_path / "x.mcap"
    existing.write_bytes(b"")
    for args, needle in [((str(existing), "--interface", "udp_multicast"), "exists"),
                         ((str(tmp_path / "x.log"),), "ends in .mcap"),
                         ((str(tmp_path / "v.mcap"), "--interface", "virtual"), "virtual"),
                         ((str(tmp_path / "b.mcap"), "--buses", "field"), "--buses"),
                         ((str(tmp_path / "d.mcap"), "--duration-s", "0"), "must be > 0")]:
        r = robot_emu("record", *args, timeout=60)
        assert r.returncode == 2 and r.stderr.startswith("error: ") and needle in r.stderr, (args, r.stderr)


def test_a_stalled_recorder_counts_what_its_socket_dropped_and_exits_1(tmp_path):
    """udp_multicast: SIGSTOP the recorder, send more than its 64 KiB buffer holds; the
    kernel's per-socket drop counter accounts for every frame not recorded."""
    port = unique_port()
    path = tmp_path / "d.mcap"
    proc = start_recorder(path, port, "--receive-buffer-kib", "64", "--no-decode")
    sender = Sender(port)
    try:
        proc.send_signal(signal.SIGSTOP)
        sender.send(3000, spacing_s=0.0002)
        proc.send_signal(signal.SIGCONT)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        sender.close()
    assert proc.returncode == 1, err                    # record exits 1 when frames were dropped
    report = json.loads(out.strip().splitlines()[-1])
    recorded, drops = report["frames"]["robot_bus"], report["drops"]["robot_bus"]
    assert drops > 0 and recorded + drops == 3000, (recorded, drops)
    assert len(sync_cycles(path)) == recorded
    meta = Capture(path).metadata[META_RECORDER]
    assert json.loads(meta["interface_drops"]) == {"robot_bus": drops}
    assert "dropped frames" in err and f"robot_bus {drops}" in err
