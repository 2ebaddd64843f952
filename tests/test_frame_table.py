"""The frame table (robot_bus.frames) is the one statement of the wire: the codec's
structs are compiled from it, the C headers and its own summary agree with it."""
import math
import re
from pathlib import Path

import pytest

from c_kernels import SOURCE_DIR
from robot_bus import frames
from robot_bus import protocol as p


def test_kernel_flags_are_the_joint_law_headers():
    text = (Path(SOURCE_DIR) / "joint_law.h").read_text()
    defined = [(int(v), name, " ".join(c.split()))
               for name, v, c in re.findall(r"#define (JL_FLAG_\w+) (\d+)\s*/\*\s*(.*?)\s*\*/",
                                            text, re.S)]
    assert list(frames.KERNEL_FLAGS) == defined


def test_the_codec_packs_with_the_tables_structs():
    for kind, struct_ in (("SYNC", p._SYNC), ("COMMAND", p._COMMAND), ("NMT", p._NMT),
                          ("EMCY", p._EMCY), ("SDO_REQUEST", p._SDO),
                          ("STATUS", p.encode_status.__globals__["_S"]),
                          ("SENSORS", p.decode_sensors.__globals__["_S"]),
                          ("MOTOR_TORQUE", p.decode_motor_torque.__globals__["_S"])):
        assert struct_ is frames.LAYOUTS[kind].struct


def test_a_field_added_to_the_status_table_is_in_its_codec(monkeypatch):
    """STATUS's codec is compiled from its row of the table: one more field there (here a
    measured motor position) is a member, an SI property, an encoder argument and a
    checked decode, with no other change."""
    status = frames.LAYOUTS["STATUS"]
    q1 = frames.Field("q1", "i", "measured motor position", scale=frames.POSITION_LSB_RAD,
                      unit="rad", role="measurement")
    monkeypatch.setitem(frames.LAYOUTS, "STATUS", frames.Layout(
        "STATUS", (*status.fields, q1), status.base, status.node_ids, fd=status.fd))
    cls, encode, decode = p._compile_frame("STATUS", "Status", "test")
    data = encode(70000, p.JointState.OPERATIONAL, 3, 0.25, -1.5, 2.0, 0.5)
    assert len(data) == status.length + 4
    got = decode(data)
    assert got == cls(70000 & 0xFFFF, p.JointState.OPERATIONAL, 3, 2 ** 22, -150, 200, 2 ** 23)
    assert got.q1_rad == 0.5 and got.readings == (0.25, -1.5, 2.0, 0.5)
    assert math.isnan(decode(encode(1, 1, 0, 0.0, 0.0, 0.0, math.nan)).q1_rad)
    with pytest.raises(p.FrameLengthError):
        decode(p.encode_status(1, 1, 0, 0.0, 0.0, 0.0))


def test_classify_is_the_table():
    for cob_id in range(0x800):
        entry = frames.FRAMES.get(cob_id)
        if entry is None:
            with pytest.raises(p.UnknownFrameError):
                p.classify(cob_id)
            continue
        layout, node_id = entry
        kind = p.classify(cob_id)
        assert (kind.name, kind.length, kind.fd, kind.node_id) == (
            layout.kind, layout.length, layout.fd, node_id), hex(cob_id)


def test_the_modules_summary_table_is_the_table():
    rows = re.findall(r"^(\w[\w ]*?)\s+(0x[0-9a-f]{3})( \+ n)?\s+(\d+)\s+(classic|FD\+BRS)",
                      frames.__doc__, re.M)
    summary = {name.strip().upper().replace(" ", "_"): (int(base, 16), bool(per_node),
                                                         int(length), kind == "FD+BRS")
               for name, base, per_node, length, kind in rows}
    table = {k: (l.base, l.node_ids is not None, l.length, l.fd)
             for k, l in frames.LAYOUTS.items()}
    assert summary == table


def test_every_frame_has_one_bus_and_the_plant_bus_carries_only_sensors_and_torques():
    on_plant = {layout.kind for layout, _ in frames.FRAMES.values()
                if layout.bus == frames.PLANT_BUS}
    assert on_plant == {"SENSORS", "MOTOR_TORQUE"}
    assert frames.bus_of(p.SENSORS_BASE + 3) == "plant"
    assert frames.bus_of(p.COMMAND_ID) == frames.bus_of(0x7FF) == "robot"
