"""Captures laid out as ros2_socketcan and rosbag2 write them, made here with mcap_ros2's
own writer: the default namespace (``/from_can_bus``, ``/from_can_bus_fd``, every frame
``frame_id: "can"``) and one namespace per bus (``/can0/from_can_bus``, ...).  The topic's
namespace names a channel; in the default namespace the frame_id does; ``--remap`` maps
either onto the names a user wants."""
import pytest
from mcap_ros2.writer import Writer

from robot_bus import protocol as p
from robot_bus.capture import ros2
from robot_bus.capture.frames import CapturedFrame
from robot_bus.capture.reader import Capture
from robot_emu.cli import main

T0_NS = 1_700_000_000_000_000_000
# ros2_socketcan's definitions (can_msgs/msg/Frame, ros2_socketcan_msgs/msg/FdFrame), with
# their dependencies concatenated as rosbag2 stores a schema
FRAME_DEF = ros2.FRAME_SCHEMA
FD_FRAME_DEF = ros2.FD_FRAME_SCHEMA


def _header(t_ns, frame_id="can"):
    return {"stamp": {"sec": t_ns // 10**9, "nanosec": t_ns % 10**9}, "frame_id": frame_id}


def write_bag(path, messages):
    """messages: (topic, t_ns, fields) with fields of can_msgs/Frame or FdFrame."""
    with open(path, "wb") as f:
        writer = Writer(f)
        classic = writer.register_msgdef("can_msgs/msg/Frame", FRAME_DEF)
        fd = writer.register_msgdef("ros2_socketcan_msgs/msg/FdFrame", FD_FRAME_DEF)
        for topic, t_ns, fields in messages:
            schema = fd if topic.endswith("_fd") else classic
            writer.write_message(topic, schema, {"header": _header(t_ns, fields.pop("frame_id",
                                                                               "can")),
                                                 **fields}, log_time=t_ns, publish_time=t_ns)
        writer.finish()
    return path


def classic(ident, data=b"", **kw):
    d = {"id": ident, "is_rtr": False, "is_extended": False, "is_error": False,
         "dlc": len(data), "data": list(data.ljust(8, b"\0"))}
    d.update(kw)
    return d


def fd(ident, data):
    return {"id": ident, "is_extended": False, "is_error": False, "len": len(data),
            "data": list(data)}


SYNC = p.encode_sync(7)
SENSORS = p.encode_sensors(7, 1, 0.5, 0.25, -3.0)


def test_the_default_namespace_reads_as_the_frame_ids_channel_and_remaps(tmp_path, capsys):
    bag = write_bag(tmp_path / "default.mcap", [
        ("/from_can_bus_fd", T0_NS, fd(p.SYNC_ID, SYNC)),
        ("/from_can_bus_fd", T0_NS + 1000, fd(p.SENSORS_BASE + 1, SENSORS)),
        ("/from_can_bus", T0_NS + 2000, classic(0x123, is_rtr=True, dlc=3)),
        ("/from_can_bus", T0_NS + 3000, classic(0x701, b"\x05")),
    ])
    cap = Capture(bag)
    assert cap.channel_names() == ["can"]
    frames = list(cap.frames())
    assert frames == [
        CapturedFrame(T0_NS, "can", p.SYNC_ID, SYNC, is_fd=True),
        CapturedFrame(T0_NS + 1000, "can", p.SENSORS_BASE + 1, SENSORS, is_fd=True),
        CapturedFrame(T0_NS + 2000, "can", 0x123, b"", is_remote=True, dlc=3),
        CapturedFrame(T0_NS + 3000, "can", 0x701, b"\x05"),
    ]
    log = tmp_path / "default.log"
    assert main(["convert", str(bag), str(log), "--remap", "vcan0=can"]) == 0
    lines = log.read_text().splitlines()
    assert [ln.split()[1] for ln in lines] == ["vcan0"] * 4
    assert lines[2].split()[2] == "123#R3"


def test_one_namespace_per_bus_keeps_the_buses_apart(tmp_path):
    bag = write_bag(tmp_path / "namespaced.mcap", [
        ("/can0/from_can_bus_fd", T0_NS, fd(p.SYNC_ID, SYNC)),
        ("/can1/from_can_bus_fd", T0_NS + 1000, fd(p.SENSORS_BASE + 1, SENSORS)),
        ("/can0/from_can_bus", T0_NS + 2000, classic(0x701, b"\x05")),
        ("/can1/to_can_bus", T0_NS + 3000, classic(0x10, b"\x01")),     # sent by the node
    ])
    cap = Capture(bag)
    assert cap.channel_names() == ["can0", "can1"]
    frames = list(cap.frames())
    assert [(f.channel, f.arbitration_id, f.is_rx) for f in frames] == [
        ("can0", p.SYNC_ID, True), ("can1", p.SENSORS_BASE + 1, True), ("can0", 0x701, True),
        ("can1", 0x10, False)]
    assert [f.channel for f in cap.frames(channels=["can1"])] == ["can1", "can1"]
    out = tmp_path / "mapped.mcap"
    assert main(["convert", str(bag), str(out), "--remap", "vcan0=can0,vcan1=can1"]) == 0
    assert Capture(out).channel_names() == ["vcan0", "vcan1"]
    import json
    from robot_bus.capture import META_CAPTURE
    roles = {n: v["role"] for n, v in json.loads(
        Capture(out).metadata[META_CAPTURE]["channels"]).items()}
    assert roles == {"vcan0": "robot", "vcan1": "plant"}


@pytest.mark.parametrize("topic, parsed", [
    ("/from_can_bus", ("", False, True)), ("/from_can_bus_fd", ("", True, True)),
    ("/to_can_bus", ("", False, False)), ("/robot/can1/from_can_bus_fd", ("robot/can1", True, True)),
    ("/vcan0/from_can_bus", ("vcan0", False, True)), ("/vcan0/joint_states", None),
    ("//from_can_bus", None),
])
def test_raw_topics_name_their_channel_by_namespace(topic, parsed):
    assert ros2.parse_raw_topic(topic) == parsed
