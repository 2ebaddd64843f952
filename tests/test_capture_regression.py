"""Regression replay (`robot-emu replay IN.mcap --check`, robot_emu.regression).

Captures are recorded in process (robot_emu.capture_run.record_in_process, a
short lockstep run) and rewritten with CaptureWriter to plant a difference.
Where a report names the first difference, the expectation comes from the
recordings themselves (a flipped bit at a known place, or a byte-wise diff of
two recordings against the wire layout of docs/protocol.md), not from the
module's own decoder.
"""
import argparse
import json
import os
import random
import struct
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import yaml

from conftest import with_scenario
from test_bus_emulator import short_config

from robot_bus import protocol as p
from robot_bus.node import Node, run_in_process as run_nodes
from robot_bus.capture import CaptureError, CapturedFrame
from robot_bus.capture.reader import Capture
from robot_bus.capture.recorder import (PythonCanSource, Recorder, capture_attachments,
                                        capture_metadata)
from robot_bus.capture.writer import Attachment, CaptureWriter
from robot_bus.transport import bus_config, open_bus
from robot_emu import regression
from robot_emu.regression.engine import _foreign
from robot_emu.capture_run import record_in_process
from robot_emu.commands.launch import add_bus_arguments
from robot_emu.config import ConfigError
from robot_emu.wiring import NODE_NAMES, Built, RunConfig, build_node, open_node_buses, prepare

ROOT = Path(__file__).resolve().parents[1]
CYCLES_S = 0.2          # 200 lockstep cycles: the move starts at 0.05 s
CONTROLLER_IDS = {p.NMT_ID, p.SYNC_ID, p.COMMAND_ID, p.HEARTBEAT_BASE + p.CONTROLLER_NODE_ID,
                  p.EMCY_BASE + p.CONTROLLER_NODE_ID} | {p.SDO_REQUEST_BASE + j for j in range(1, 8)}
# Wire layout (docs/protocol.md): byte offset -> field, for the frames whose field is checked
LAYOUT = {
    "STATUS": [(0, 2, "cycle16"), (2, 3, "state"), (3, 4, "flags"), (4, 8, "q2_rad"),
               (8, 10, "tau_nm"), (10, 12, "tau_m_nm")],
    "MOTOR_TORQUE": [(0, 2, "cycle16"), (2, 3, "flags"), (3, 4, "control"), (4, 8, "tau_m_nm")],
    "SENSORS": [(0, 2, "cycle16"), (2, 3, "status"), (3, 4, "reserved"), (4, 8, "q1_rad"),
                (8, 12, "q2_rad"), (12, 16, "tau_nm")],
}


def record(path: Path, config: RunConfig) -> Path:
    out, reports, _nodes = record_in_process(config, path, decoded=False)
    assert all(r["exit_code"] == 0 for r in reports.values()), reports
    return out


def rewrite(src: Path, dst: Path, transform=lambda i, f: f, *, metadata=True, attachments=True,
            channels=None, run_config: str | None = None, **writer_options) -> Path:
    """Copy a capture frame by frame; ``transform(index, frame)`` -> frame or None (dropped)."""
    cap = Capture(src)
    atts = []
    if attachments:
        for name in cap.attachment_names():
            data = cap.attachment(name)
            if name == "run_config.json" and run_config is not None:
                data = run_config.encode()
            atts.append(Attachment(name, "application/json" if name.endswith(".json")
                                   else "text/plain", data))
    with CaptureWriter(dst, metadata=cap.metadata if metadata else None, attachments=atts,
                       **writer_options) as w:
        for i, frame in enumerate(cap.frames()):
            frame = transform(i, frame)
            if frame is None:
                continue
            if channels is not None:
                frame = frame._replace(channel=channels[frame.channel])
            w.write_frame(frame)
    return dst


def parse(*argv) -> argparse.Namespace:
    """The flags as `robot-emu replay` parses them (capture positional, bus flags, ours)."""
    parser = argparse.ArgumentParser()
    parser.add_argument("capture")
    add_bus_arguments(parser)
    regression.add_arguments(parser)
    return parser.parse_args([str(a) for a in argv])


def check(capsys, *argv) -> tuple[int, str, dict]:
    args = parse(*argv)
    assert args.check
    report_path = Path(str(args.capture) + ".report.json")
    args.report_json = str(report_path)
    code = regression.run(args)
    return code, capsys.readouterr().out, json.loads(report_path.read_text())


def cycle_of(frame: CapturedFrame) -> int:
    return struct.unpack_from("<H", frame.data)[0]


def first_byte_difference(a: Path, b: Path, ids) -> tuple[CapturedFrame, CapturedFrame, int]:
    """The earliest frame (in a's order) among ``ids`` whose bytes differ from b's
    frame of the same COB-ID and rank, and the first differing byte offset."""
    def by_id(path):
        out = {}
        for i, f in enumerate(Capture(path).frames()):
            if f.arbitration_id in ids and not (f.arbitration_id & 0x780 == p.HEARTBEAT_BASE):
                out.setdefault(f.arbitration_id, []).append((i, f))
        return out
    fa, fb = by_id(a), by_id(b)
    assert fa.keys() == fb.keys()
    best = None
    for cob in fa:
        assert len(fa[cob]) == len(fb[cob]), hex(cob)
        for (i, x), (_j, y) in zip(fa[cob], fb[cob]):
            if x.data != y.data:
                if best is None or i < best[0]:
                    best = (i, x, y)
                break
    assert best is not None, "the two recordings have the same answers"
    _, x, y = best
    offset = next(k for k in range(len(x.data)) if x.data[k] != y.data[k])
    return x, y, offset


def field_at(frame_name: str, offset: int) -> str:
    return next(name for lo, hi, name in LAYOUT[frame_name] if lo <= offset < hi)


@pytest.fixture(scope="module")
def base_config() -> RunConfig:
    return prepare(short_config(CYCLES_S))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, base_config) -> Path:
    return record(tmp_path_factory.mktemp("regression") / "run.mcap", base_config)


# --- identical ----------------------------------------------------------------------

def test_a_lockstep_fixed_point_capture_checks_bit_identical(recorded, capsys):
    code, out, rep = check(capsys, recorded, "--as", "robot-controller", "--check")
    assert code == 0, out
    assert "result: bit-identical" in out
    assert rep["identical"] and rep["total_differences"] == 0
    # every recorded answer was compared: the capture's own count of them
    cap = list(Capture(recorded).frames())
    answers = [f for f in cap if f.arbitration_id & 0x780 in
               (p.STATUS_BASE, p.SENSORS_BASE, p.MOTOR_TORQUE_BASE, p.SDO_RESPONSE_BASE)
               and f.arbitration_id not in CONTROLLER_IDS]
    compared = rep["compared"]
    assert (compared["STATUS"] + compared["SENSORS"] + compared["MOTOR_TORQUE"]
            + compared["SDO_RESPONSE"]) == len(answers)
    syncs = [f for f in cap if f.arbitration_id == p.SYNC_ID]
    assert rep["cycles"] == len(syncs) == round(CYCLES_S / 1e-3)
    assert rep["replayed_frames"] == sum(f.arbitration_id in CONTROLLER_IDS for f in cap)


# --- a planted difference -------------------------------------------------------------

def test_one_flipped_bit_in_a_recorded_status_is_named(recorded, tmp_path, capsys):
    target_cycle, joint, byte, bit = 150, 5, 10, 0      # STATUS tau_m_nm, its lowest bit
    seen = {}

    def flip(i, f):
        if f.arbitration_id == p.STATUS_BASE + joint and cycle_of(f) == target_cycle:
            seen["original"] = f
            data = bytearray(f.data)
            data[byte] ^= 1 << bit
            return f._replace(data=bytes(data))
        return f
    bad = rewrite(recorded, tmp_path / "flipped.mcap", flip)
    assert "original" in seen
    code, out, rep = check(capsys, bad, "--check")
    assert code == 1, out
    first = rep["first_difference"]
    assert (first["kind"], first["cycle"], first["frame"], first["cob_id"], first["node"]) == \
        ("differs", target_cycle, "STATUS", 0x185, joint)
    f0 = first["fields"][0]
    assert f0["field"] == "tau_m_nm"
    original = struct.unpack_from("<h", seen["original"].data, 10)[0]
    assert f0["live_raw"] == original
    assert f0["recorded_raw"] == original ^ 1
    assert f0["recorded"] == f"{(original ^ 1) * 0.01:.9g} N m"
    assert rep["total_differences"] == 1 and rep["differences"] == {"STATUS": {"differs": 1}}
    assert f"first difference: cycle {target_cycle}: STATUS of joint-5 (COB-ID 0x185), " \
           f"field tau_m_nm: recorded raw {original ^ 1}" in out
    assert "differing frames by kind: STATUS 1 (1 differs)" in out


def test_other_gains_for_one_axis_are_found_where_the_recordings_first_differ(
        recorded, base_config, tmp_path, capsys):
    # a second run whose gains file differs in axis 3's K_D only
    gains = yaml.safe_load((ROOT / "robot_emu/data/lwr7_gains.yaml").read_text())
    gains["axes"][2]["kd_nms_per_rad"] *= 1.2
    gains_path = tmp_path / "gains.yaml"
    gains_path.write_text(yaml.safe_dump(gains))
    cfg = short_config(CYCLES_S)
    cfg = replace(cfg, gains=str(gains_path))
    other = record(tmp_path / "other_gains.mcap", prepare(cfg))
    # the robot controller of that run (it uploads the other gains), the answers of the
    # first; its heartbeats come by the wall clock (their number varies), so ours stay
    sent = CONTROLLER_IDS - {p.HEARTBEAT_BASE + p.CONTROLLER_NODE_ID}
    theirs = [f for f in Capture(other).frames() if f.arbitration_id in sent]
    ours = [f for f in Capture(recorded).frames() if f.arbitration_id in sent]
    assert [f.arbitration_id for f in theirs] == [f.arbitration_id for f in ours]
    changed = [(a, b) for a, b in zip(ours, theirs) if a.data != b.data]
    kd = p.JOINT_OBJECT_BY_NAME["kd_nms_per_rad"]
    assert [a.arbitration_id for a, _ in changed] == [0x603]
    sdo = p.decode_sdo(changed[0][1].data)
    assert (sdo.index, sdo.subindex) == (kd.index, kd.subindex)
    queue = iter(theirs)
    spliced = rewrite(recorded, tmp_path / "spliced.mcap",
                      lambda i, f: next(queue)._replace(time_ns=f.time_ns)
                      if f.arbitration_id in sent else f)
    code, out, rep = check(capsys, spliced, "--check")
    assert code == 1, out
    answer_ids = {i for i in range(0x800) if i not in CONTROLLER_IDS}
    rec, live, offset = first_byte_difference(recorded, other, answer_ids)
    name = p.classify(rec.arbitration_id).name
    first = rep["first_difference"]
    assert (first["cycle"], first["cob_id"], first["frame"]) == (cycle_of(rec), rec.arbitration_id, name)
    assert first["node"] == 3
    assert first["fields"][0]["field"] == field_at(name, offset)
    assert rec.data.hex().upper() in first["recorded"] and live.data.hex().upper() in first["live"]
    # nothing is missing or extra: the same frames, other values; at first joint 3's only
    for frame, kinds in rep["differences"].items():
        assert set(kinds) == {"differs"}, rep["differences"]
    assert all(d["node"] == 3 for d in rep["listed"] if d["cycle"] == first["cycle"])


def test_a_live_joint_with_another_configuration_is_found(recorded, base_config, tmp_path, capsys):
    """--run-config: live nodes not as recorded (joint 3's derivative filter); the first
    difference is where a recording with that configuration first differs."""
    cfg = RunConfig.from_json(base_config.to_json())
    joints = list(cfg.derived.joints)
    joints[2] = replace(joints[2], derivative_filter_s=2 * joints[2].derivative_filter_s)
    cfg = replace(cfg, derived=replace(cfg.derived, joints=joints))
    other = record(tmp_path / "other_filter.mcap", cfg)
    run_config = tmp_path / "run.json"
    run_config.write_text(cfg.to_json())
    code, out, rep = check(capsys, recorded, "--check", "--run-config", run_config)
    assert code == 1, out
    assert "run configuration from --run-config" in out
    rec, _live, offset = first_byte_difference(recorded, other,
                                               {i for i in range(0x800) if i not in CONTROLLER_IDS})
    name = p.classify(rec.arbitration_id).name
    first = rep["first_difference"]
    assert (first["cycle"], first["cob_id"], first["node"]) == (cycle_of(rec), rec.arbitration_id, 3)
    assert first["fields"][0]["field"] == field_at(name, offset)


# --- one joint ------------------------------------------------------------------------

def test_single_joint_replay_is_bit_identical(recorded, capsys):
    code, out, rep = check(capsys, recorded, "--as", "robot-controller,plant", "--joint", "3")
    assert code == 0, out
    assert "result: bit-identical" in out and "live joint-3" in out
    cap = list(Capture(recorded).frames())
    assert rep["compared"]["MOTOR_TORQUE"] == sum(f.arbitration_id == 0x303 for f in cap)
    assert rep["compared"]["STATUS"] == sum(f.arbitration_id == 0x183 for f in cap)
    assert rep["compared"]["SDO_RESPONSE"] == sum(f.arbitration_id == 0x583 for f in cap) == 9
    assert "SENSORS" not in rep["compared"]


def test_single_joint_with_perturbed_recorded_sensors_names_the_motor_torque(
        recorded, tmp_path, capsys):
    target_cycle = 120

    def perturb(i, f):
        if f.arbitration_id == p.SENSORS_BASE + 3 and cycle_of(f) == target_cycle:
            data = bytearray(f.data)
            q1 = struct.unpack_from("<i", data, 4)[0]
            struct.pack_into("<i", data, 4, q1 + 1024)      # q1 + 0.06 mrad: ~70 N m, unsaturated
            return f._replace(data=bytes(data))
        return f
    bad = rewrite(recorded, tmp_path / "sensors.mcap", perturb)
    code, out, rep = check(capsys, bad, "--joint", "3")
    assert code == 1, out
    first = rep["first_difference"]
    assert (first["cycle"], first["frame"], first["cob_id"], first["node"]) == \
        (target_cycle, "MOTOR_TORQUE", 0x303, 3)
    assert first["fields"][0]["field"] == "tau_m_nm"
    assert first["fields"][0]["recorded_raw"] != first["fields"][0]["live_raw"]
    assert all(d["cycle"] >= target_cycle for d in rep["listed"])
    assert set(rep["differences"]) <= {"MOTOR_TORQUE", "STATUS"}
    assert "first difference: cycle 120: MOTOR_TORQUE of joint-3 (COB-ID 0x303), field tau_m_nm" in out


def test_all_joints_fed_with_the_recorded_sensors_are_bit_identical(recorded, capsys):
    code, out, rep = check(capsys, recorded, "--as", "robot-controller,plant")
    assert code == 0, out
    assert "live joint-1, joint-2, joint-3, joint-4, joint-5, joint-6, joint-7," in out
    assert "plant" not in out.split("live ", 1)[1].split(",")[0]
    cap = list(Capture(recorded).frames())
    assert rep["compared"]["MOTOR_TORQUE"] == sum(f.arbitration_id & 0x780 == p.MOTOR_TORQUE_BASE
                                                  for f in cap)


def test_a_truncated_capture_is_checked_up_to_its_end(recorded, tmp_path, capsys):
    """A recorder killed mid-run leaves a file without summary: compared as far as it goes."""
    small = rewrite(recorded, tmp_path / "chunks.mcap", chunk_size_bytes=4096, compression="none")
    data = small.read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[:len(data) * 6 // 10])
    assert Capture(cut).truncated
    syncs = sum(f.arbitration_id == p.SYNC_ID for f in Capture(cut).frames())
    assert 50 < syncs < round(CYCLES_S / 1e-3)
    code, out, rep = check(capsys, cut, "--joint", "3")
    assert code == 0, out
    assert rep["cycles"] == syncs
    assert "the capture is truncated" in out


def test_a_damaged_chunk_ends_the_check_where_it_begins(recorded, tmp_path, capsys):
    """Everything before a damaged chunk is whole: compared up to it, like a truncation."""
    small = rewrite(recorded, tmp_path / "chunks.mcap", chunk_size_bytes=4096, compression="none")
    data = bytearray(small.read_bytes())
    chunks, pos = [], 8
    while data[pos] != 0x0F:                       # top-level records up to DataEnd
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06:
            chunks.append(pos)
        pos += 9 + length
    damaged = chunks[len(chunks) // 2]
    data[damaged + 200] ^= 0xFF                    # inside its (uncompressed) records
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    cap = Capture(bad)
    assert cap.intact_until_ns is not None and cap.frames_lost > 0
    syncs = sum(f.arbitration_id == p.SYNC_ID for f in cap.frames(end_ns=cap.intact_until_ns))
    assert 50 < syncs < round(CYCLES_S / 1e-3)
    code, out, rep = check(capsys, bad, "--joint", "3")
    assert code == 0, out
    assert rep["cycles"] == syncs
    assert "compared up to its first damaged chunk" in out and f"chunk at byte {damaged}" in out


def test_a_capture_without_metadata_like_a_converted_candump_log(recorded, base_config, tmp_path,
                                                                  capsys):
    """No robot_emu.capture metadata, no attachments, SocketCAN channel names: the COB-IDs
    say which bus a frame is of, the run configuration comes from --run-config."""
    bare = rewrite(recorded, tmp_path / "candump.mcap", metadata=False, attachments=False,
                   channels={"robot_bus": "vcan0", "plant_bus": "vcan1"})
    assert Capture(bare).metadata == {} and Capture(bare).attachment_names() == []
    with pytest.raises(CaptureError, match="no run_config.json attachment.*--run-config"):
        check(capsys, bare, "--joint", "3")
    run_config = tmp_path / "run.json"
    run_config.write_text(base_config.to_json())
    code, out, rep = check(capsys, bare, "--joint", "3", "--run-config", run_config)
    assert code == 0, out
    assert "no robot_emu.capture metadata: frames assigned to the robot and plant bus by COB-ID" in out
    assert rep["compared"]["MOTOR_TORQUE"] == sum(f.arbitration_id == 0x303
                                                  for f in Capture(recorded).frames())


# --- bad input ------------------------------------------------------------------------------

def test_a_realtime_capture_is_refused(recorded, base_config, tmp_path, capsys):
    cfg = RunConfig.from_json(base_config.to_json())
    cfg = replace(cfg, pacing="realtime")
    rt = rewrite(recorded, tmp_path / "realtime.mcap", run_config=cfg.to_json())
    with pytest.raises(CaptureError, match="realtime pacing.*only lockstep guarantees.*"
                                           "--pacing lockstep"):
        check(capsys, rt, "--check")


def test_a_capture_without_controller_frames_is_refused(recorded, tmp_path, capsys):
    plant_only = rewrite(recorded, tmp_path / "plant_only.mcap",
                         lambda i, f: f if f.channel == "plant_bus" else None)
    with pytest.raises(CaptureError, match=r"no robot controller frames \(no SYNC"):
        check(capsys, plant_only, "--check")


def test_a_capture_that_starts_mid_run_is_refused(recorded, tmp_path, capsys):
    frames = list(Capture(recorded).frames())
    sync_10 = next(i for i, f in enumerate(frames)
                   if f.arbitration_id == p.SYNC_ID and p.decode_sync(f.data) == 10)
    late = rewrite(recorded, tmp_path / "late.mcap", lambda i, f: f if i >= sync_10 else None)
    with pytest.raises(CaptureError, match="no NMT START before the first SYNC \\(cycle 10\\)"):
        check(capsys, late, "--check")


def test_single_joint_needs_the_plant_bus(recorded, tmp_path, capsys):
    robot_only = rewrite(recorded, tmp_path / "robot_only.mcap",
                         lambda i, f: f if f.channel == "robot_bus" else None)
    with pytest.raises(CaptureError, match="no recorded SENSORS of joint 3 \\(COB-ID 0x283\\)"):
        check(capsys, robot_only, "--joint", "3")


@pytest.mark.parametrize("argv, message", [
    (["--as", "plant"], "always plays the recorded robot controller"),
    (["--as", "robot-controller,joint-3"], "'joint-3' is not a recorded role"),
    (["--as", "robot-controller", "--joint", "3"], "use --as robot-controller,plant --joint 3"),
    (["--joint", "8"], "joints are 1..7"),
    (["--check", "--no-launch"], "--no-launch expects live nodes on a real bus"),
])
def test_bad_flags_are_refused(recorded, capsys, argv, message):
    with pytest.raises(ConfigError, match=message):
        check(capsys, recorded, *argv)


# --- float kernel ---------------------------------------------------------------------

def test_float_kernel_in_lockstep_is_bit_identical_on_one_host(tmp_path, capsys):
    cfg = with_scenario(short_config(0.1), variant="float")
    path = record(tmp_path / "float.mcap", prepare(cfg))
    code, out, rep = check(capsys, path, "--check")
    assert code == 0, out
    assert rep["variant"] == "float"
    assert "result: bit-identical (the float kernel on this host and build" in out


# --- live nodes as processes -------------------------------------------------------------

def test_live_nodes_as_processes_over_udp_multicast(recorded, capsys):
    port = random.Random(os.getpid() ^ time.time_ns()).randrange(40000, 60000, 2)
    code, out, rep = check(capsys, recorded, "--check", "--interface", "udp_multicast",
                           "--port", port)
    assert code == 0, out
    assert "started as processes" in out and f":{port}" in out
    assert "result: bit-identical" in out


def test_no_launch_checks_a_joint_that_is_already_on_the_bus(recorded, base_config, tmp_path,
                                                            capsys):
    """The HIL case: the joint under test is somebody else's process (here `robot-emu node`)."""
    port = random.Random(os.getpid() ^ time.time_ns()).randrange(40000, 60000, 2)
    cfg = RunConfig.from_json(base_config.to_json())
    cfg = replace(cfg, bus=bus_config("udp_multicast", robot_port=port))
    run_config = tmp_path / "joint3.json"
    run_config.write_text(cfg.to_json())
    node = subprocess.Popen([sys.executable, "-m", "robot_emu", "node", "joint-3", "--run-config",
                             str(run_config), "--json"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        code, out, rep = check(capsys, recorded, "--joint", "3", "--interface", "udp_multicast",
                               "--port", port, "--no-launch")
        node_out, node_err = node.communicate(timeout=30)
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()
    assert code == 0, out
    assert "your nodes (--no-launch)" in out and "result: bit-identical" in out
    assert "HEARTBEAT" not in rep["compared"]     # it booted before the check listened
    assert node.returncode == 0, node_err        # the replayed NMT STOP ended it
    cap = list(Capture(recorded).frames())
    assert rep["compared"]["MOTOR_TORQUE"] == sum(f.arbitration_id == 0x303 for f in cap)


# --- somebody else on the bus ------------------------------------------------------------

class Injector(Node):
    """A third party on the robot bus (cansend, a fault injector): at SYNC(at_cycle) it sends
    a 3-byte COMMAND, a 1-byte STATUS of joint 1 and an unknown COB-ID."""

    name = "injector"

    def __init__(self, at_cycle: int):
        super().__init__(heartbeat_period_s=0)
        self.at_cycle = at_cycle

    def subscriptions(self):
        return {"robot": [p.SYNC_ID, p.NMT_ID]}

    def start(self, now_ns):
        pass

    def on_frame(self, role, arbitration_id, data, now_ns):
        if arbitration_id == p.SYNC_ID and p.decode_sync(data) == self.at_cycle:
            self.send("robot", p.COMMAND_ID, bytes((1, 2, 3)), fd=True)
            self.send("robot", p.STATUS_BASE + 1, b"\0", fd=True)
            self.send("robot", 0x123, bytes.fromhex("DEADBEEF"))
        elif arbitration_id == p.NMT_ID and p.decode_nmt(data)[0] == p.NmtCommand.STOP:
            self.done = True


def record_with_injector(path: Path, config: RunConfig, injector: Node) -> Path:
    """record_in_process with one more node on the robot bus."""
    bus = config.bus
    sources = [PythonCanSource(f"{role}_bus", role, bus.endpoint(role), fd=bus.fd)
               for role in ("robot", "plant")]
    writer = CaptureWriter(path, metadata=capture_metadata(bus, sources),
                           attachments=capture_attachments(config.to_json()))
    recorder = Recorder(sources, writer)
    built = Built(config)
    nodes = [build_node(n, built) for n in NODE_NAMES]
    buses = {n.name: open_node_buses(n, bus) for n in nodes}
    buses[injector.name] = {"robot": open_bus(bus.robot, fd=bus.fd)}
    try:
        run_nodes(nodes + [injector], buses, timeout_s=300)
        recorder.drain()
        recorder.stop("end of run")
    finally:
        for b in buses.values():
            for bb in set(b.values()):
                bb.shutdown()
        recorder.finish()
    assert all(n.exit_code == 0 for n in nodes), [n.report() for n in nodes]
    return path


def test_frames_somebody_else_injected_are_left_out_with_the_complaints_about_them(
        base_config, tmp_path, capsys):
    """Only the recorded controller is replayed: an injected 3-byte COMMAND is not (the
    controller never sends one), nor compared the joints' EMCYs about it (their cycle stamp
    depends on when it arrived against the plant bus; in the QEMU guest they came one cycle
    apart); the injected 1-byte STATUS no node of ours sends is not an answer."""
    path = record_with_injector(tmp_path / "injected.mcap", base_config, Injector(at_cycle=100))
    cap = list(Capture(path).frames())
    emcy = [f for f in cap if p.EMCY_BASE + 1 <= f.arbitration_id <= p.EMCY_BASE + 7]
    assert len(emcy) == 7
    assert {p.decode_emcy(f.data).code for f in emcy} == {p.EmcyCode.FRAME_LENGTH}
    assert sum(f.arbitration_id == 0x181 and len(f.data) == 1 for f in cap) == 1
    code, out, rep = check(capsys, path, "--check")
    assert code == 0, out
    assert rep["compared"].get("EMCY", 0) == 0
    refused = ("recorded frames on an answer's COB-ID that the codec refuses (not sent by a "
               "node: injected?)")
    assert rep["not_compared"][refused] == 1
    assert rep["not_compared"][regression.FOREIGN_INPUT] == 1
    assert rep["not_compared"][regression.FOREIGN_REACTION] == 7
    assert f"not compared: 1 {refused}" in out
    injected_command = sum(f.arbitration_id == p.COMMAND_ID and len(f.data) == 3 for f in cap)
    assert injected_command == 1
    assert rep["replayed_frames"] == sum(f.arbitration_id in CONTROLLER_IDS for f in cap) - 1


def test_a_foreign_command_is_told_from_the_controllers_by_its_cycle_stamp():
    ok = p.encode_command(5, p.CommandMode.TRACK, 0x7F, [0.0] * 7, [0.0] * 7)
    other = p.encode_command(1, p.CommandMode.TRACK, 0x7F, [0.0] * 7, [0.0] * 7)
    kind = p.classify(p.COMMAND_ID)
    frame = lambda data: CapturedFrame(0, "robot_bus", p.COMMAND_ID, data, True)
    assert not _foreign(frame(ok), kind, 5, command_seen=False)
    assert _foreign(frame(ok), kind, 5, command_seen=True)        # a second one
    assert _foreign(frame(other), kind, 5, command_seen=False)    # another cycle
    assert _foreign(frame(ok[:3]), kind, 5, command_seen=False)   # undecodable


# --- the command line ---------------------------------------------------------------------

def cli(*argv, timeout=300):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "robot_emu", "replay", *map(str, argv)],
                          capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)


def test_cli_check_of_a_capture_recorded_by_launch_record(tmp_path):
    """Nine processes over udp_multicast recorded by launch's own recorder process, then
    checked through the command line: exit status 0, bit-identical."""
    port = random.Random(os.getpid() ^ time.time_ns()).randrange(40000, 60000, 2)
    capture = tmp_path / "launched.mcap"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    launch = subprocess.run(
        [sys.executable, "-m", "robot_emu", "launch", "--interface", "udp_multicast", "--port",
         str(port), "--pacing", "lockstep", "--duration-s", "0.15", "--quiet", "--out",
         str(tmp_path / "launch"), "--record", str(capture)],
        capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    assert launch.returncode == 0, launch.stdout + launch.stderr
    r = cli(capture, "--as", "robot-controller", "--check")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "result: bit-identical" in r.stdout
    assert "start-up and 150 cycles" in r.stdout


def test_cli_check_of_a_candump_log_converted_to_mcap(recorded, base_config, tmp_path):
    """candump -L log (microsecond times, vcan0/vcan1) -> MCAP with --run-config -> check."""
    log, back = tmp_path / "run.log", tmp_path / "from_candump.mcap"
    run_config = tmp_path / "run.json"
    run_config.write_text(base_config.to_json())
    for argv in (["convert", recorded, log, "--remap", "vcan0=robot_bus,vcan1=plant_bus"],
                 ["convert", log, back, "--run-config", run_config]):
        r = subprocess.run([sys.executable, "-m", "robot_emu", *map(str, argv)],
                           capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert r.returncode == 0, r.stdout + r.stderr
    assert Capture(back).channel_names() == ["vcan0", "vcan1"]
    r = cli(back, "--joint", "3")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "result: bit-identical" in r.stdout


def test_cli_bad_input_is_exit_status_2(recorded, tmp_path):
    bare = rewrite(recorded, tmp_path / "bare.mcap", attachments=False)
    r = cli(bare, "--check")
    assert r.returncode == 2
    assert "error:" in r.stderr and "run_config.json" in r.stderr and "--run-config" in r.stderr


def test_a_float_joint_passes_a_fixed_point_capture_within_a_stated_tolerance(tmp_path, capsys):
    """--tolerance-nm / --tolerance-rad: a float (or foreign) joint's answers to a fixed-
    point capture differ in the last bits; within the tolerance they count as equal, and the
    report says by how much they differed, field by field; beyond it they do not.  The
    joints are fed the recorded sensors: with a live plant, a last-bit difference now and
    then moves an encoder by a count (K_D x 1 count / 1.5 ms: 1.2 N m on axis 2) or flips
    stiction, which is the plant parting, not the joint's numerics."""
    fixed = prepare(short_config(0.1))
    path = record(tmp_path / "fixed.mcap", fixed)
    float_config = tmp_path / "float.json"
    float_config.write_text(prepare(with_scenario(fixed, variant="float")).to_json())
    live = ("--as", "robot-controller,plant")
    code, out, rep = check(capsys, path, "--check", *live, "--run-config", float_config)
    assert code == 1 and rep["total_differences"] > 0, out
    code, out, rep = check(capsys, path, "--check", *live, "--run-config", float_config,
                           "--tolerance-nm", "0.5", "--tolerance-rad", "1e-4")
    assert code == 0, out
    assert "result: within tolerance (0.5 N m, 0.0001 rad): " in out
    tolerated = rep["tolerated"]
    assert {"tau_m_nm"} <= set(tolerated) and all(
        0 < t["largest"] <= (0.5 if t["unit"] == "N m" else 1e-4) for t in tolerated.values())
    worst_nm = max(t["largest"] for t in tolerated.values() if t["unit"] == "N m")
    code, out, rep = check(capsys, path, "--check", *live, "--run-config", float_config,
                           "--tolerance-nm", f"{worst_nm / 2!r}", "--tolerance-rad", "1e-4")
    assert code == 1 and "differing frame" in out
