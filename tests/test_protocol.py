"""robot_bus.protocol: the codec, and the DBC file against it (cantools)."""
import importlib.util
import math
import struct
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from robot_bus import protocol as p
from conftest import require

try:
    import cantools
except ImportError:  # pragma: no cover - cantools is a test dependency
    cantools = None

ROOT = Path(__file__).resolve().parents[1]
DBC_PATH = ROOT / "robot_bus" / "data" / "robot_bus.dbc"
SERVICE_NODES = p.JOINT_NODE_IDS + (p.CONTROLLER_NODE_ID, p.PLANT_NODE_ID)

u16 = st.integers(0, 0xFFFF)
u8 = st.integers(0, 0xFF)
cycles = st.integers(0, 0xFFFFFFFF)
raw32 = st.integers(*p.VALID_INT32)     # raw values; the type's minimum is the invalid marker
raw16 = st.integers(*p.VALID_INT16)
axes7 = lambda s: st.tuples(*([s] * p.N_AXES))  # noqa: E731
POS, BUS, PLANT = p.POSITION_LSB_RAD, p.BUS_TORQUE_LSB_NM, p.PLANT_TORQUE_LSB_NM


def half_even(x: float) -> int:
    return round(x)


# --- COB-IDs ------------------------------------------------------------------------

def expected_kinds():
    kinds = {p.NMT_ID: ("NMT", None), p.SYNC_ID: ("SYNC", None), p.COMMAND_ID: ("COMMAND", None)}
    for n in p.JOINT_NODE_IDS:
        kinds[p.STATUS_BASE + n] = ("STATUS", n)
        kinds[p.SENSORS_BASE + n] = ("SENSORS", n)
        kinds[p.MOTOR_TORQUE_BASE + n] = ("MOTOR_TORQUE", n)
        kinds[p.SDO_RESPONSE_BASE + n] = ("SDO_RESPONSE", n)    # the joints serve SDO
        kinds[p.SDO_REQUEST_BASE + n] = ("SDO_REQUEST", n)
    for n in SERVICE_NODES:
        kinds[p.EMCY_BASE + n] = ("EMCY", n)
        kinds[p.HEARTBEAT_BASE + n] = ("HEARTBEAT", n)
    return kinds


def accepted_ids():
    out = {}
    for i in range(0x800):
        try:
            out[i] = p.classify(i)
        except p.UnknownFrameError:
            pass
    return out


def test_classify_accepts_exactly_the_documented_cob_ids():
    got = {i: (k.name, k.node_id) for i, k in accepted_ids().items()}
    assert got == expected_kinds()


def test_classify_gives_the_codecs_lengths_and_formats():
    lengths = {"NMT": 2, "SYNC": 4, "COMMAND": 64, "STATUS": 12, "SENSORS": 16,
               "MOTOR_TORQUE": 8, "EMCY": 8, "HEARTBEAT": 1, "SDO_RESPONSE": 8, "SDO_REQUEST": 8}
    fd = {"SYNC", "COMMAND", "STATUS", "SENSORS", "MOTOR_TORQUE"}
    for kind in accepted_ids().values():
        assert kind.length == lengths[kind.name]
        assert kind.fd == (kind.name in fd)


@pytest.mark.parametrize("cob_id", [0x001, 0x07F, 0x088, 0x08F, 0x180, 0x188, 0x190, 0x1A0,
                                    0x201, 0x280, 0x290, 0x300, 0x308, 0x310, 0x400, 0x481,
                                    0x580, 0x588, 0x590, 0x5A0, 0x600, 0x610, 0x620, 0x700,
                                    0x77F, 0x7FF, 0x800, 0x881,
                                    0x981, 0x1200, 0x1FFFFFFF, -1])
def test_unknown_cob_ids(cob_id):
    with pytest.raises(p.UnknownFrameError, match="is not .*frame of this protocol"):
        p.classify(cob_id)
    with pytest.raises(p.UnknownFrameError):
        p.decode(cob_id, b"\0" * 8)


def test_error_hierarchy():
    for exc in (p.FrameLengthError, p.FrameValueError, p.UnknownFrameError):
        assert issubclass(exc, p.ProtocolError)
    assert issubclass(p.ProtocolError, p.RobotBusError)


# --- round trips --------------------------------------------------------------------

@given(cycles)
def test_sync_round_trip(cycle):
    data = p.encode_sync(cycle)
    assert len(data) == p.SYNC_LENGTH == 4
    assert p.decode_sync(data) == cycle
    assert p.decode(p.SYNC_ID, data)[1] == cycle


@pytest.mark.parametrize("cycle", [-1, 2 ** 32])
def test_sync_refuses_cycles_outside_uint32(cycle):
    with pytest.raises(p.FrameValueError, match="SYNC: cycle .* outside 0..4294967295"):
        p.encode_sync(cycle)


@given(cycles, st.sampled_from(p.CommandMode), st.integers(0, 127), axes7(raw32), axes7(raw16))
def test_command_round_trip_exact_on_wire_values(cycle, mode, mask, q_raw, g_raw):
    data = p.encode_command(cycle, mode, mask, [r * POS for r in q_raw], [r * BUS for r in g_raw])
    assert type(data) is bytes and len(data) == p.COMMAND_LENGTH
    c = p.decode_command(data)
    assert (c.cycle16, c.mode, c.enable_mask) == (cycle & 0xFFFF, mode, mask)
    assert c.q2d_raw == q_raw and c.gravity_raw == g_raw
    assert c.q2d_rad == tuple(r * POS for r in q_raw)
    assert c.gravity_nm == tuple(r * BUS for r in g_raw)
    assert [c.enabled(a) for a in p.JOINT_NODE_IDS] == [bool(mask >> (a - 1) & 1)
                                                         for a in p.JOINT_NODE_IDS]


@given(axes7(st.floats(-127.9, 127.9)), axes7(st.floats(-327.6, 327.6)))
def test_command_rounds_to_the_nearest_lsb(q, g):
    c = p.decode_command(p.encode_command(0, p.CommandMode.TRACK, 0, q, g))
    for x, y in zip(q, c.q2d_rad):
        assert abs(x - y) <= POS / 2
    for x, y, r in zip(g, c.gravity_nm, c.gravity_raw):
        assert abs(x - y) <= BUS / 2 * (1 + 1e-9)
        assert r == half_even(x / BUS)


def test_command_argument_checks():
    with pytest.raises(p.FrameValueError, match="COMMAND: need 7 set-points, 7 feed-forward"):
        p.encode_command(0, p.CommandMode.TRACK, 0, [0.0] * 6, [0.0] * 7)
    with pytest.raises(p.FrameValueError, match=r"^COMMAND: enable mask = 0x80 has bits beyond "
                                                r"axis 7 \(accepted: 0x00..0x7f"):
        p.encode_command(0, p.CommandMode.TRACK, 0x80, [0.0] * 7, [0.0] * 7)
    with pytest.raises(p.FrameValueError, match="COMMAND: enable mask = -1 is negative"):
        p.encode_command(0, p.CommandMode.TRACK, -1, [0.0] * 7, [0.0] * 7)
    with pytest.raises(p.FrameValueError, match="COMMAND: q2d_rad = None is not a sequence of 7"):
        p.encode_command(0, p.CommandMode.TRACK, 0, None, [0.0] * 7)


@given(cycles, st.sampled_from(p.JointState), u8, raw32, raw16, raw16)
def test_status_round_trip(cycle, state, flags, q2, tau, tau_m):
    data = p.encode_status(cycle, state, flags, q2 * POS, tau * BUS, tau_m * BUS)
    assert len(data) == p.STATUS_LENGTH
    s = p.decode_status(data)
    assert s == p.Status(cycle & 0xFFFF, state, flags, q2, tau, tau_m)
    assert (s.q2_rad, s.tau_nm, s.tau_m_nm) == (q2 * POS, tau * BUS, tau_m * BUS)


@given(cycles, st.integers(0, 3), raw32, raw32, raw32)
def test_sensors_round_trip(cycle, status, q1, q2, tau):
    data = p.encode_sensors(cycle, status, q1 * POS, q2 * POS, tau * PLANT)
    assert len(data) == p.SENSORS_LENGTH
    s = p.decode_sensors(data)
    assert (s.cycle16, int(s.status), s.q1_raw, s.q2_raw, s.tau_raw) == (
        cycle & 0xFFFF, status, q1, q2, tau)
    assert (s.q1_rad, s.q2_rad, s.tau_nm) == (q1 * POS, q2 * POS, tau * PLANT)


@given(cycles, u8, st.integers(0, 1), raw32)
def test_motor_torque_round_trip(cycle, flags, control, tau):
    data = p.encode_motor_torque(cycle, flags, control, tau * PLANT)
    assert len(data) == p.MOTOR_TORQUE_LENGTH
    m = p.decode_motor_torque(data)
    assert (m.cycle16, m.flags, int(m.control), m.tau_m_raw) == (cycle & 0xFFFF, flags, control, tau)
    assert m.tau_m_nm == tau * PLANT and m.brake == bool(control)


@pytest.mark.parametrize("command", list(p.NmtCommand))
@pytest.mark.parametrize("node", [0, *SERVICE_NODES])
def test_nmt_round_trip(command, node):
    assert p.decode_nmt(p.encode_nmt(command, node)) == (command, node)


@pytest.mark.parametrize("state", list(p.NmtState))
def test_heartbeat_round_trip(state):
    data = p.encode_heartbeat(state)
    assert len(data) == 1 and p.decode_heartbeat(data) == state


@given(st.sampled_from(p.EmcyCode), u8, cycles, u16)
def test_emcy_round_trip(code, state, cycle, detail):
    e = p.decode_emcy(p.encode_emcy(code, state, cycle, detail))
    assert (e.code, e.node_state, e.cycle16, e.detail) == (code, state, cycle & 0xFFFF, detail)
    if code == p.EmcyCode.NO_ERROR:
        assert e.error_register == 0
    else:
        assert e.error_register == (0x11 if int(code) >> 12 == 8 else 0x01)


def _object_values(obj):
    if obj.kind == "f":
        return st.floats(-1e30, 1e30)
    bits = 8 * obj.size
    return st.integers(-(1 << bits - 1), (1 << bits - 1) - 1) if obj.kind.islower() \
        else st.integers(0, (1 << bits) - 1)


@pytest.mark.parametrize("obj", p.JOINT_OBJECTS, ids=lambda o: o.name)
@settings(max_examples=25)
@given(data=st.data())
def test_sdo_round_trips_for_every_object(obj, data):
    value = data.draw(_object_values(obj))
    for encode, specifiers in ((p.encode_sdo_download, p.SDO_DOWNLOAD),
                               (p.encode_sdo_upload_response, p.SDO_UPLOAD)):
        f = p.decode_sdo(encode(obj, value))
        assert (f.command, f.index, f.subindex, f.size) == (specifiers[obj.size], obj.index,
                                                            obj.subindex, obj.size)
        assert not f.is_abort
        assert p.unpack_value(obj, f.data) == (p.float32(value) if obj.kind == "f" else value)
        assert f.data[obj.size:] == b"\0" * (4 - obj.size)
    req = p.decode_sdo(p.encode_sdo_upload_request(obj))
    assert (req.command, req.index, req.subindex, req.size) == (0x40, obj.index, obj.subindex, None)
    ack = p.decode_sdo(p.encode_sdo_download_response(obj.index, obj.subindex))
    assert (ack.command, ack.index, ack.subindex, ack.size) == (0x60, obj.index, obj.subindex, None)


@pytest.mark.parametrize("code", list(p.SdoAbort))
def test_sdo_abort(code):
    f = p.decode_sdo(p.encode_sdo_abort(0x2000, 1, code))
    assert f.is_abort and f.abort_code == code and (f.index, f.subindex) == (0x2000, 1)
    assert p.abort_name(code) == code.name.lower().replace("_", " ")
    assert p.abort_name(0x12345678) == "abort 0x12345678"


def test_sdo_value_checks():
    u8obj = p.JOINT_OBJECT_BY_NAME["commit_gains"]
    fobj = p.JOINT_OBJECT_BY_NAME["kp_nm_per_rad"]
    for bad in (256, -1):
        with pytest.raises(p.FrameValueError,
                           match=rf"^SDO: commit_gains = {bad} is outside 0..255 \(the u8 range\)$"):
            p.encode_sdo_download(u8obj, bad)
    for bad in (1.5, 1.0, "1", None, True):
        with pytest.raises(p.FrameValueError, match="^SDO: commit_gains = .* is not an integer"):
            p.encode_sdo_upload_response(u8obj, bad)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(p.FrameValueError,
                           match="^SDO: kp_nm_per_rad = .* N m/rad is not a finite number"):
            p.encode_sdo_download(fobj, bad)
    assert p.JOINT_OBJECT_BY_KEY[(0x2000, 1)] is fobj


def test_decode_dispatches_on_the_cob_id():
    cases = [
        (p.NMT_ID, p.encode_nmt(p.NmtCommand.START, 0), p.decode_nmt),
        (p.SYNC_ID, p.encode_sync(7), p.decode_sync),
        (p.COMMAND_ID, p.encode_command(7, p.CommandMode.HOLD, 3, [0.1] * 7, [1.0] * 7),
         p.decode_command),
    ]
    for n in p.JOINT_NODE_IDS:
        cases += [
            (p.STATUS_BASE + n, p.encode_status(7, p.JointState.OPERATIONAL, 1, 0.1, 2, 3),
             p.decode_status),
            (p.SENSORS_BASE + n, p.encode_sensors(7, 1, 0.1, 0.2, 3.0), p.decode_sensors),
            (p.MOTOR_TORQUE_BASE + n, p.encode_motor_torque(7, 0, 1, -4.0),
             p.decode_motor_torque),
            (p.SDO_REQUEST_BASE + n, p.encode_sdo_abort(1, 2, 3), p.decode_sdo),
            (p.SDO_RESPONSE_BASE + n, p.encode_sdo_abort(1, 2, 3), p.decode_sdo),
        ]
    for n in SERVICE_NODES:
        cases += [
            (p.EMCY_BASE + n, p.encode_emcy(p.EmcyCode.FRAME_STALE, 2, 7, 0x181), p.decode_emcy),
            (p.HEARTBEAT_BASE + n, p.encode_heartbeat(p.NmtState.OPERATIONAL), p.decode_heartbeat),
        ]
    for cob_id, data, decoder in cases:
        kind, value = p.decode(cob_id, data)
        assert kind == p.classify(cob_id) and value == decoder(data)
        # memoryview and bytearray payloads decode the same
        assert p.decode(cob_id, bytearray(data))[1] == value
        assert p.decode(cob_id, memoryview(data))[1] == value


# --- commands are refused, measurements carry the invalid marker -----------------------

SAT_CASES = [
    (200.0, POS, p.INT32, p.INT32[1]), (-200.0, POS, p.INT32, p.INT32[0]),
    (math.inf, POS, p.INT32, p.INT32[1]), (-math.inf, POS, p.INT32, p.INT32[0]),
    (1e300, POS, p.INT32, p.INT32[1]),
    (400.0, BUS, p.INT16, p.INT16[1]), (-400.0, BUS, p.INT16, p.INT16[0]),
    (1e9, PLANT, p.INT32, p.INT32[1]), (-1e9, PLANT, p.INT32, p.INT32[0]),
    (-1e9, PLANT, p.VALID_INT32, -p.INT32[1]),
]


@pytest.mark.parametrize("value,lsb,limits,raw", SAT_CASES)
def test_saturating_round_saturates_never_wraps(value, lsb, limits, raw):
    assert p.saturating_round(value, lsb, limits) == (raw, True)


def test_saturating_round_is_half_to_even_and_flags_only_real_saturation():
    lim = p.INT16
    assert p.saturating_round(2.5, 1.0, lim) == (2, False)
    assert p.saturating_round(3.5, 1.0, lim) == (4, False)
    assert p.saturating_round(-2.5, 1.0, lim) == (-2, False)
    assert p.saturating_round(32767.4, 1.0, lim) == (32767, False)
    assert p.saturating_round(32767.6, 1.0, lim) == (32767, True)
    assert p.saturating_round(-32768.4, 1.0, lim) == (-32768, False)
    assert p.saturating_round(-32768.6, 1.0, lim) == (-32768, True)


def test_saturating_round_refuses_nan_and_bad_arguments():
    with pytest.raises(p.FrameValueError, match="saturating_round: value = nan is not a number "
                                                "with a raw value"):
        p.saturating_round(math.nan, 1.0, p.INT16)
    for args in (("1", 1.0, p.INT16), (1.0, 0.0, p.INT16), (1.0, math.nan, p.INT16),
                 (1.0, 1.0, (1, 0)), (1.0, 1.0, (0.5, 1)), (1.0, 1.0, None), (1.0, 1.0, "ab")):
        with pytest.raises(p.FrameValueError, match="^saturating_round: "):
            p.saturating_round(*args)


def _command(q2d=(0.0,) * 7, gravity=(0.0,) * 7):
    return p.encode_command(0, p.CommandMode.TRACK, 0x7F, list(q2d), list(gravity))


def _with(value, axis, other=0.0):
    return [value if a == axis else other for a in p.JOINT_NODE_IDS]


@pytest.mark.parametrize("axis", [1, 3, 7])
@pytest.mark.parametrize("value,problem", [
    (math.nan, r"nan rad is not a finite number \(accepted: -128..\+128 rad\)"),
    (math.inf, r"inf rad is not a finite number"), (-math.inf, r"-inf rad is not a finite number"),
    (200.0, r"200.0 rad is outside the wire range -128..\+128 rad"),
    (-128.0, r"-128.0 rad is outside the wire range"),   # raw -2^31 is the marker, no value
    (1e300, r"1e\+300 rad is outside the wire range"),
    (10 ** 400, r"1000000000.* rad is outside the wire range"),
    ("0.5", r"'0.5' is not a number \(accepted: a finite number in -128..\+128 rad\)"),
    (None, r"None is not a number"), (True, r"True is not a number"),
])
def test_command_refuses_a_set_point_without_a_wire_value_naming_the_axis(axis, value, problem):
    with pytest.raises(p.FrameValueError, match=rf"^COMMAND: q2d of axis {axis} = {problem}"):
        _command(q2d=_with(value, axis))


@pytest.mark.parametrize("axis", [2, 7])
@pytest.mark.parametrize("value,problem", [
    (math.nan, r"nan N m is not a finite number \(accepted: -327.675..\+327.675 N m\)"),
    (327.68, r"327.68 N m is outside the wire range -327.675..\+327.675 N m"),
    (-327.68, r"-327.68 N m is outside the wire range"), (-1e4, r"-10000.0 N m is outside"),
    ([1.0], r"\[1.0\] is not a number"),
])
def test_command_refuses_a_gravity_torque_without_a_wire_value_naming_the_axis(axis, value,
                                                                              problem):
    with pytest.raises(p.FrameValueError, match=rf"^COMMAND: gravity of axis {axis} = {problem}"):
        _command(gravity=_with(value, axis))


def test_command_range_ends_half_an_lsb_beyond_the_last_value():
    c = p.decode_command(_command(q2d=_with(128.0 - 2 ** -24, 1, -128.0 + 2 ** -24),
                                  gravity=_with(327.674, 2, -327.674)))
    assert c.q2d_raw == (p.INT32[1],) + (-p.INT32[1],) * 6
    assert c.gravity_raw == (-32767, 32767) + (-32767,) * 5
    with pytest.raises(p.FrameValueError, match="q2d of axis 1 = 128.0 rad is outside"):
        _command(q2d=_with(128.0, 1))       # raw 2^31: no int32
    with pytest.raises(p.FrameValueError, match="gravity of axis 1 = 327.68 N m is outside"):
        _command(gravity=_with(327.68, 1))


@pytest.mark.parametrize("value,problem", [
    (math.nan, r"nan N m is not a finite number \(accepted: -32768..\+32768 N m\)"),
    (-math.inf, r"-inf N m is not a finite number"),
    (4e4, r"40000.0 N m is outside the wire range -32768..\+32768 N m"),
    (-32768.0, r"-32768.0 N m is outside the wire range"), ("1", r"'1' is not a number"),
])
def test_motor_torque_refuses_a_torque_without_a_wire_value(value, problem):
    with pytest.raises(p.FrameValueError, match=rf"^MOTOR_TORQUE: tau_m = {problem}"):
        p.encode_motor_torque(0, 0, 0, value)


def test_the_examples_of_the_leaks_are_refused():
    with pytest.raises(p.FrameValueError, match=r"^SDO: kp_nm_per_rad = 1e\+300 N m/rad is outside "
                                                r"the float32 range -3.4028235e\+38..\+3.4028235e\+38$"):
        p.encode_sdo_download(p.JOINT_OBJECT_BY_NAME["kp_nm_per_rad"], 1e300)
    with pytest.raises(p.FrameValueError, match=r"^HEARTBEAT: state = 300 is not a value of NmtState "
                                                r"\(accepted: 0 \(BOOT_UP\), 4 \(STOPPED\)"):
        p.encode_heartbeat(300)


@pytest.mark.parametrize("call,match", [
    (lambda: p.encode_sync(-1), r"^SYNC: cycle = -1 is outside 0..4294967295$"),
    (lambda: p.encode_sync(2 ** 32), r"^SYNC: cycle = 4294967296 is outside 0..4294967295$"),
    (lambda: p.encode_status(1.0, 2, 0, 0, 0, 0), r"^STATUS: cycle = 1.0 is not an integer"),
    (lambda: p.encode_sensors(-5, 0, 0, 0, 0), r"^SENSORS: cycle = -5 is outside"),
    (lambda: p.encode_emcy(0, 0, None), r"^EMCY: cycle = None is not an integer"),
    (lambda: p.encode_command(0, 3, 0, [0] * 7, [0] * 7),
     r"^COMMAND: mode = 3 is not a value of CommandMode \(accepted: 1 \(TRACK\), 2 \(HOLD\)\)$"),
    (lambda: p.encode_command(0, p.JointState.OPERATIONAL, 0, [0] * 7, [0] * 7),
     r"^COMMAND: mode = JointState.OPERATIONAL is of JointState, not of CommandMode"),
    (lambda: p.encode_status(0, 6, 0, 0, 0, 0), r"^STATUS: state = 6 is not a value of JointState"),
    (lambda: p.encode_status(0, 2, 256, 0, 0, 0), r"^STATUS: flags = 256 is outside 0..255$"),
    (lambda: p.encode_status(0, 2, 0, "a", 0, 0), r"^STATUS: q2 = 'a' is not a number"),
    (lambda: p.encode_sensors(0, 4, 0, 0, 0),
     r"^SENSORS: status = 0x04 has undefined bits \(defined: 0x01 brake engaged, 0x02 torque held\)$"),
    (lambda: p.encode_sensors(0, p.MotorControl.BRAKE, 0, 0, 0),
     r"^SENSORS: status = MotorControl.BRAKE is not an integer of SensorStatus bits"),
    (lambda: p.encode_sensors(0, 0, 0, None, 0), r"^SENSORS: q2 = None is not a number"),
    (lambda: p.encode_motor_torque(0, 0, 2, 0.0),
     r"^MOTOR_TORQUE: control = 0x02 has undefined bits \(defined: 0x01 brake\)$"),
    (lambda: p.encode_motor_torque(0, 0, -1, 0.0), r"^MOTOR_TORQUE: control = -1 is outside one byte"),
    (lambda: p.encode_motor_torque(0, -1, 0, 0.0), r"^MOTOR_TORQUE: flags = -1 is outside 0..255$"),
    (lambda: p.encode_nmt(p.NmtCommand.START, 128),
     r"^NMT: node id = 128 is outside 0..127 \(0: every node\)$"),
    (lambda: p.encode_nmt(0x03), r"^NMT: command = 3 is not a value of NmtCommand"),
    (lambda: p.encode_emcy(0x1234, 0, 0), r"^EMCY: error code = 4660 is not a value of EmcyCode"),
    (lambda: p.encode_emcy(p.EmcyCode.FRAME_STALE, 256, 0), r"^EMCY: node state = 256 is outside 0..255$"),
    (lambda: p.encode_emcy(p.EmcyCode.FRAME_STALE, 0, 0, 0x10000),
     r"^EMCY: detail = 65536 is outside 0..65535$"),
    (lambda: p.encode_sdo_abort(0x10000, 0, 1), r"^SDO: index = 65536 is outside 0..65535$"),
    (lambda: p.encode_sdo_abort(0, 256, 1), r"^SDO: subindex = 256 is outside 0..255$"),
    (lambda: p.encode_sdo_abort(0, 0, -1), r"^SDO: abort code = -1 is outside 0..4294967295$"),
    (lambda: p.encode_sdo_download_response(1.5, 0), r"^SDO: index = 1.5 is not an integer"),
    (lambda: p.encode_sdo_download("kp_nm_per_rad", 1.0),
     r"^SDO: object = 'kp_nm_per_rad' is not an SdoObject"),
    (lambda: p.encode_sdo_upload_request(None), r"^SDO: object = None is not an SdoObject"),
])
def test_encoders_refuse_values_without_a_wire_value(call, match):
    with pytest.raises(p.FrameValueError, match=match):
        call()


def test_nan_measurement_is_the_invalid_marker_on_the_wire_and_nan_decoded():
    data = p.encode_status(0, p.JointState.BRAKED, 2, math.nan, math.nan, math.nan)
    assert data[4:] == struct.pack("<ihh", p.INVALID_INT32, p.INVALID_INT16, p.INVALID_INT16)
    s = p.decode_status(data)
    assert (s.q2_raw, s.tau_raw, s.tau_m_raw) == (p.INVALID_INT32, p.INVALID_INT16, p.INVALID_INT16)
    assert all(math.isnan(x) for x in (s.q2_rad, s.tau_nm, s.tau_m_nm))
    assert s == p.decode_status(data)       # raw fields: equal even though NaN != NaN
    z = p.decode_sensors(p.encode_sensors(0, 0, math.nan, math.inf, -math.inf))
    assert (z.q1_raw, z.q2_raw, z.tau_raw) == (p.INVALID_INT32,) * 3
    assert all(math.isnan(x) for x in (z.q1_rad, z.q2_rad, z.tau_nm))
    # one invalid reading does not spoil the others
    z = p.decode_sensors(p.encode_sensors(0, 0, 0.5, math.nan, -2.0))
    assert (z.q1_rad, z.tau_nm) == (0.5, -2.0) and math.isnan(z.q2_rad)
    assert p.position_to_wire(math.nan) == p.plant_torque_to_wire(math.nan) == p.INVALID_INT32
    assert p.bus_torque_to_wire(math.nan) == p.INVALID_INT16
    assert (p.INVALID_INT32, p.INVALID_INT16) == (-2 ** 31, -2 ** 15)


def test_measurement_beyond_the_range_saturates_to_max_never_to_the_marker():
    z = p.decode_sensors(p.encode_sensors(0, 0, 1e9, -1e9, -4e4))
    assert (z.q1_raw, z.q2_raw, z.tau_raw) == (p.INT32[1], -p.INT32[1], -p.INT32[1])
    assert (z.q1_rad, z.q2_rad) == (p.POSITION_RANGE_RAD[1], p.POSITION_RANGE_RAD[0])
    s = p.decode_status(p.encode_status(0, p.JointState.HOLD, 0, -128.0, 1e6, -1e300))
    assert (s.q2_raw, s.tau_raw, s.tau_m_raw) == (-p.INT32[1], 32767, -32767)
    assert (s.tau_nm, s.tau_m_nm) == p.BUS_TORQUE_RANGE_NM[::-1]
    assert p.decode_status(p.encode_status(0, 2, 0, 10 ** 400, 0, 0)).q2_raw == p.INT32[1]
    assert p.POSITION_RANGE_RAD == (-128.0 + 2 ** -24, 128.0 - 2 ** -24)
    assert p.BUS_TORQUE_RANGE_NM == (-327.67, 327.67)
    assert p.PLANT_TORQUE_RANGE_NM == (-32768.0 + 2 ** -16, 32768.0 - 2 ** -16)


@pytest.mark.parametrize("raw,bits,implausible", [
    (p.INVALID_INT32, 32, True), (p.INT32[1], 32, True), (-p.INT32[1], 32, True),
    (p.INT32[1] - 1, 32, False), (0, 32, False), (p.INVALID_INT16, 32, False),
    (p.INVALID_INT16, 16, True), (32767, 16, True), (-32767, 16, True), (-32766, 16, False),
])
def test_is_implausible_raw_flags_the_marker_and_the_saturation_values(raw, bits, implausible):
    assert p.is_implausible_raw(raw, bits) is implausible


def test_is_implausible_raw_on_decoded_frames():
    z = p.decode_sensors(p.encode_sensors(0, 0, math.nan, 1e9, 3.0))
    assert [p.is_implausible_raw(r, 32) for r in (z.q1_raw, z.q2_raw, z.tau_raw)] == \
        [True, True, False]
    s = p.decode_status(p.encode_status(0, 2, 0, 0.1, -1e3, math.nan))
    assert [p.is_implausible_raw(s.q2_raw, 32), p.is_implausible_raw(s.tau_raw, 16),
            p.is_implausible_raw(s.tau_m_raw, 16)] == [False, True, True]


@pytest.mark.parametrize("raw,bits", [(0, 8), (0, 64), (0, 16.0), (0, True), (2 ** 31, 32),
                                      (-2 ** 15 - 1, 16), (1.0, 32), (None, 16), ("0", 32)])
def test_is_implausible_raw_refuses_what_is_no_raw_measurement(raw, bits):
    with pytest.raises(p.FrameValueError, match="^is_implausible_raw: "):
        p.is_implausible_raw(raw, bits)


def test_decoders_refuse_the_invalid_marker_in_command_fields():
    good = bytearray(_command())
    q = bytearray(good)
    q[4 + 8 * 2:8 + 8 * 2] = struct.pack("<i", p.INVALID_INT32)       # 8 bytes per axis
    with pytest.raises(p.FrameValueError, match=r"^COMMAND: q2d of axis 3 is raw -2147483648, the "
                                                r"invalid marker, which no command carries"):
        p.decode_command(q)
    g = bytearray(good)
    g[8 + 8 * 6:10 + 8 * 6] = struct.pack("<h", p.INVALID_INT16)
    with pytest.raises(p.FrameValueError, match=r"^COMMAND: gravity of axis 7 is raw -32768"):
        p.decode_command(g)
    v = bytearray(good)
    v[10 + 8 * 1:12 + 8 * 1] = struct.pack("<h", p.INVALID_INT16)
    with pytest.raises(p.FrameValueError, match=r"^COMMAND: q2d_dot of axis 2 is raw -32768"):
        p.decode_command(v)
    with pytest.raises(p.FrameValueError, match=r"^MOTOR_TORQUE: tau_m is raw -2147483648"):
        p.decode_motor_torque(struct.pack("<HBBi", 0, 0, 0, p.INVALID_INT32))
    # a measurement's marker is a legal frame
    assert math.isnan(p.decode_status(struct.pack("<HBBihh", 0, 2, 0, 0, p.INVALID_INT16, 0)).tau_nm)


# --- malformed frames ---------------------------------------------------------------

DECODERS = [("NMT", p.decode_nmt, 2), ("SYNC", p.decode_sync, 4),
            ("COMMAND", p.decode_command, 64), ("STATUS", p.decode_status, 12),
            ("SENSORS", p.decode_sensors, 16), ("MOTOR_TORQUE", p.decode_motor_torque, 8),
            ("HEARTBEAT", p.decode_heartbeat, 1), ("EMCY", p.decode_emcy, 8),
            ("SDO", p.decode_sdo, 8)]


@pytest.mark.parametrize("name,decoder,length", DECODERS, ids=[d[0] for d in DECODERS])
def test_wrong_length_names_frame_and_expected_length(name, decoder, length):
    for n in sorted({0, length - 1, length + 1, 64} - {length}):
        with pytest.raises(p.FrameLengthError, match=rf"^{name}: {n} data bytes, expected {length}$"):
            decoder(b"\0" * n)


def _command_with(mode=1, mask=0):
    return struct.pack("<HBB", 0, mode, mask) + b"\0" * (p.COMMAND_LENGTH - 4)


@pytest.mark.parametrize("decoder,data,match", [
    (p.decode_command, _command_with(mode=0), r"COMMAND: mode = 0 is not one of 1 \(TRACK\), 2 \(HOLD\)"),
    (p.decode_command, _command_with(mode=3), r"COMMAND: mode = 3"),
    (p.decode_command, _command_with(mask=0x80), r"COMMAND: enable mask 0x80 has bits beyond axis 7"),
    (p.decode_status, struct.pack("<HBBihh", 0, 6, 0, 0, 0, 0), r"STATUS: state = 6 is not one of 0 \(BOOT\)"),
    (p.decode_sensors, struct.pack("<HBBiii", 0, 0x04, 0, 0, 0, 0), r"SENSORS: status 0x04 has undefined bits"),
    (p.decode_sensors, struct.pack("<HBBiii", 0, 0x80, 0, 0, 0, 0), r"SENSORS: status 0x80"),
    (p.decode_motor_torque, struct.pack("<HBBi", 0, 0, 0x02, 0), r"MOTOR_TORQUE: control 0x02 has undefined bits"),
    (p.decode_nmt, bytes((0x03, 0)), r"NMT: command = 3 is not one of 1 \(START\)"),
    (p.decode_heartbeat, bytes((0x01,)), r"HEARTBEAT: state = 1 is not one of 0 \(BOOT_UP\)"),
    (p.decode_emcy, struct.pack("<HBBHH", 0x1234, 0, 0, 0, 0), r"EMCY: error code = 4660 is not one of"),
    (p.decode_sdo, bytes((0x27,)) + b"\0" * 7, r"SDO: command specifier 0x27 is not an expedited"),
    (p.decode_sdo, bytes((0x21,)) + b"\0" * 7, r"SDO: command specifier 0x21"),
])
def test_bad_enumerations_and_undefined_bits(decoder, data, match):
    with pytest.raises(p.FrameValueError, match=match):
        decoder(data)


# --- anything in: bytes of the frame, or a ProtocolError ------------------------------

ENUM_MEMBERS = [m for e in (p.JointState, p.CommandMode, p.MotorControl, p.SensorStatus,
                            p.NmtCommand, p.NmtState, p.EmcyCode, p.SdoAbort) for m in e]
anything = st.one_of(
    st.integers(),                                              # any size
    st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True),
    st.sampled_from([-0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1e300, -1e300]),
    st.booleans(), st.none(), st.text(max_size=8), st.lists(st.integers(), max_size=8),
    st.sampled_from(ENUM_MEMBERS), st.binary(max_size=8),
)


def maybe(plausible):
    """Plausible values half of the time (for helpers with one or two arguments)."""
    return st.one_of(plausible, anything)


class Axes:
    """A per-axis argument: plausible, 7 values; hostile, one of them or the list spoilt."""

    def __init__(self, values):
        self.plausible = st.lists(values, min_size=7, max_size=7)
        self.hostile = st.one_of(
            anything, st.lists(values, max_size=9),
            st.tuples(self.plausible, st.integers(0, 6), anything).map(
                lambda x: x[0][:x[1]] + [x[2]] + x[0][x[1] + 1:]))


def _draw_args(data, strategies):
    """Plausible arguments, at most two of them replaced by hostile ones (so that encoders
    succeed often enough for the round trip to be checked, and every argument is attacked)."""
    args = []
    for s in strategies:
        args.append(data.draw(s.plausible if isinstance(s, Axes) else s))
    for i in data.draw(st.lists(st.integers(0, len(strategies) - 1), max_size=2)):
        s = strategies[i]
        args[i] = data.draw(s.hostile if isinstance(s, Axes) else anything)
    return args


def _close(value, got, lsb):
    assert abs(float(value) - got) <= lsb / 2 * (1 + 1e-9), (value, got)


def _same_int(value, got):
    assert isinstance(value, int) and not isinstance(value, bool) and int(value) == got


def _measurement_back(value, raw, lsb, bits):
    """A measurement that went out: NaN/inf as the marker, beyond the range as +-MAX,
    otherwise within half an LSB."""
    hi = (1 << bits - 1) - 1
    if isinstance(value, float) and not math.isfinite(value):
        x = value                       # NaN, +-inf: the marker
    else:                               # an int too large for a float counts as huge
        x = float(value) if abs(value) < 1e308 else math.copysign(1e308, value)
    if not math.isfinite(x):
        assert raw == -hi - 1
    elif abs(x) >= hi * lsb:
        assert raw == math.copysign(hi, x) or abs(x - raw * lsb) <= lsb / 2 * (1 + 1e-9)
    else:
        assert abs(x - raw * lsb) <= lsb / 2 * (1 + 1e-9)
        assert raw != -hi - 1


def _check_sync(args, data):
    assert p.decode_sync(data) == args[0]


def _check_command(args, data):
    cycle, mode, mask, q2d, g = args
    c = p.decode_command(data)
    assert (c.cycle16, c.mode, c.enable_mask) == (cycle & 0xFFFF, int(mode), mask)
    for x, y in zip(q2d, c.q2d_rad):
        _close(x, y, POS)
    for x, y in zip(g, c.gravity_nm):
        _close(x, y, BUS)


def _check_status(args, data):
    cycle, state, flags, q2, tau, tau_m = args
    s = p.decode_status(data)
    assert (s.cycle16, s.state, s.flags) == (cycle & 0xFFFF, int(state), flags)
    _measurement_back(q2, s.q2_raw, POS, 32)
    _measurement_back(tau, s.tau_raw, BUS, 16)
    _measurement_back(tau_m, s.tau_m_raw, BUS, 16)


def _check_sensors(args, data):
    cycle, status, q1, q2, tau = args
    s = p.decode_sensors(data)
    assert (s.cycle16, int(s.status)) == (cycle & 0xFFFF, int(status))
    _measurement_back(q1, s.q1_raw, POS, 32)
    _measurement_back(q2, s.q2_raw, POS, 32)
    _measurement_back(tau, s.tau_raw, PLANT, 32)


def _check_motor_torque(args, data):
    cycle, flags, control, tau_m = args
    m = p.decode_motor_torque(data)
    assert (m.cycle16, m.flags, int(m.control)) == (cycle & 0xFFFF, flags, int(control))
    _close(tau_m, m.tau_m_nm, PLANT)


def _check_nmt(args, data):
    assert p.decode_nmt(data) == (int(args[0]), args[1])


def _check_heartbeat(args, data):
    assert p.decode_heartbeat(data) == int(args[0])


def _check_emcy(args, data):
    code, state, cycle, detail = args
    e = p.decode_emcy(data)
    assert (e.code, e.node_state, e.cycle16, e.detail) == (int(code), state, cycle & 0xFFFF, detail)


def _check_sdo_value(args, data):
    obj, value = args
    f = p.decode_sdo(data)
    assert (f.index, f.subindex, f.size) == (obj.index, obj.subindex, obj.size)
    got = p.unpack_value(obj, f.data)
    if obj.kind == "f":
        assert got == p.float32(value) and math.isfinite(got)
        assert abs(got - value) <= abs(value) * 2 ** -24 or abs(value) < 1.2e-38
    else:
        _same_int(value, got)


def _check_sdo_request(args, data):
    f = p.decode_sdo(data)
    assert (f.command, f.index, f.subindex) == (0x40, args[0].index, args[0].subindex)


def _check_sdo_ack(args, data):
    f = p.decode_sdo(data)
    assert (f.command, f.index, f.subindex) == (0x60, args[0], args[1])


def _check_sdo_abort(args, data):
    f = p.decode_sdo(data)
    assert f.is_abort and (f.index, f.subindex, f.abort_code) == tuple(args)


any_obj = maybe(st.sampled_from(p.JOINT_OBJECTS))
ENCODERS = {
    "sync": (p.encode_sync, 4, _check_sync, (cycles,)),
    "command": (p.encode_command, 64, _check_command,
                (cycles, st.sampled_from(p.CommandMode), st.integers(0, 127),
                 Axes(st.floats(-128.5, 128.5)), Axes(st.floats(-328, 328)))),
    "status": (p.encode_status, 12, _check_status,
               (cycles, st.sampled_from(p.JointState), u8, st.floats(-200, 200),
                st.floats(-400, 400), st.floats(-400, 400))),
    "sensors": (p.encode_sensors, 16, _check_sensors,
                (cycles, st.integers(0, 3), st.floats(-200, 200), st.floats(-200, 200),
                 st.floats(-4e4, 4e4))),
    "motor_torque": (p.encode_motor_torque, 8, _check_motor_torque,
                     (cycles, u8, st.integers(0, 1), st.floats(-3.3e4, 3.3e4))),
    "nmt": (p.encode_nmt, 2, _check_nmt, (st.sampled_from(p.NmtCommand), st.integers(0, 127))),
    "heartbeat": (p.encode_heartbeat, 1, _check_heartbeat, (st.sampled_from(p.NmtState),)),
    "emcy": (p.encode_emcy, 8, _check_emcy, (st.sampled_from(p.EmcyCode), u8, cycles, u16)),
    "sdo_download": (p.encode_sdo_download, 8, _check_sdo_value,
                     (st.sampled_from(p.JOINT_OBJECTS), st.floats(-1e39, 1e39) | st.integers(-9, 300))),
    "sdo_upload_response": (p.encode_sdo_upload_response, 8, _check_sdo_value,
                            (st.sampled_from(p.JOINT_OBJECTS),
                             st.floats(-1e39, 1e39) | st.integers(-2 ** 32, 2 ** 33))),
    "sdo_upload_request": (p.encode_sdo_upload_request, 8, _check_sdo_request,
                           (st.sampled_from(p.JOINT_OBJECTS),)),
    "sdo_download_response": (p.encode_sdo_download_response, 8, _check_sdo_ack, (u16, u8)),
    "sdo_abort": (p.encode_sdo_abort, 8, _check_sdo_abort,
                  (u16, u8, st.sampled_from(p.SdoAbort) | st.integers(0, 2 ** 32 - 1))),
}


def test_every_public_encoder_is_fuzzed():
    public = {n for n in dir(p) if n.startswith("encode_")}
    assert public == {f"encode_{n}" for n in ENCODERS}


@pytest.mark.parametrize("name", sorted(ENCODERS))
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_encoders_given_anything_return_their_frame_or_raise_protocol_error(name, data):
    encoder, length, check, strategies = ENCODERS[name]
    args = _draw_args(data, strategies)
    try:
        frame = encoder(*args)
    except p.ProtocolError as exc:
        assert str(exc).split(":")[0] in ("SYNC", "COMMAND", "STATUS", "SENSORS", "MOTOR_TORQUE",
                                          "NMT", "HEARTBEAT", "EMCY", "SDO"), str(exc)
        return
    assert type(frame) is bytes and len(frame) == length
    check(args, frame)


non_bytes = st.one_of(st.none(), st.integers(), st.floats(), st.text(), st.booleans(),
                      st.lists(st.integers(0, 255), max_size=64), st.tuples(st.integers(0, 255)))
any_payload = st.one_of(st.binary(max_size=72), st.binary(max_size=72).map(bytearray),
                        st.binary(max_size=72).map(memoryview), non_bytes)


@pytest.mark.parametrize("name,decoder,length", DECODERS, ids=[d[0] for d in DECODERS])
@settings(max_examples=300, deadline=None)
@given(payload=st.one_of(any_payload, st.binary(min_size=1, max_size=48)))
def test_decoders_given_anything_return_or_raise_protocol_error(name, decoder, length, payload):
    try:
        decoder(payload)
    except p.ProtocolError as exc:
        assert str(exc).startswith(f"{name}: ")


@settings(max_examples=500, deadline=None)
@given(cob_id=st.one_of(st.integers(0, 0x7FF), anything), payload=any_payload)
def test_decode_given_anything_returns_or_raises_protocol_error(cob_id, payload):
    try:
        kind, _value = p.decode(cob_id, payload)
    except p.ProtocolError:
        return
    assert len(payload) == kind.length


@pytest.mark.parametrize("name,decoder,length", DECODERS, ids=[d[0] for d in DECODERS])
@pytest.mark.parametrize("payload", [None, 0, 12, "\0" * 12, [0] * 12, (0,) * 48, 1.5])
def test_decoders_refuse_data_that_is_not_bytes_naming_the_frame(name, decoder, length, payload):
    with pytest.raises(p.FrameValueError, match=rf"^{name}: data is .*, expected bytes "
                                                r"\(bytes, bytearray or memoryview\)$"):
        decoder(payload)


def test_decoders_take_memoryviews_of_any_item_format():
    import array
    data = p.encode_sensors(9, 1, 0.5, -0.25, 3.0)
    words = memoryview(array.array("I", data))
    assert p.decode_sensors(words) == p.decode_sensors(data)
    released = memoryview(data)
    released.release()
    with pytest.raises(p.FrameValueError, match="SENSORS: data is a released memoryview"):
        p.decode_sensors(released)


@pytest.mark.parametrize("cob_id", [True, False, 1.0, 0x181 + 0.0, "0x181", None, b"\x81", [0x181]])
def test_classify_and_decode_refuse_ids_that_are_not_integers(cob_id):
    with pytest.raises(p.UnknownFrameError, match="is not an integer, so not a frame of this"):
        p.classify(cob_id)
    with pytest.raises(p.UnknownFrameError):
        p.decode(cob_id, b"\0" * 12)


def test_classify_takes_numpy_integers():
    np = pytest.importorskip("numpy")
    assert p.classify(np.int64(0x183)) == p.classify(0x183)


HELPERS = {
    "cycle16": (p.cycle16, (anything,)),
    "cycle_delta": (p.cycle_delta, (maybe(u16), maybe(st.integers()))),
    "unwrap_cycle16": (p.unwrap_cycle16, (maybe(u16), maybe(st.integers()))),
    "unpack_value": (p.unpack_value, (any_obj, maybe(st.binary(max_size=6)))),
    "float32": (p.float32, (anything,)),
    "abort_name": (p.abort_name, (maybe(st.sampled_from(p.SdoAbort)),)),
    "saturating_round": (p.saturating_round, (anything, maybe(st.floats(1e-9, 1.0)),
                                              maybe(st.sampled_from([p.INT16, p.INT32])))),
    "position_to_wire": (p.position_to_wire, (anything,)),
    "plant_torque_to_wire": (p.plant_torque_to_wire, (anything,)),
    "bus_torque_to_wire": (p.bus_torque_to_wire, (anything,)),
    "is_implausible_raw": (p.is_implausible_raw, (maybe(raw32), maybe(st.sampled_from([16, 32])))),
    "classify": (p.classify, (anything,)),
    "enabled": (lambda mask, axis: p.decode_command(p.encode_command(
        0, 1, mask, [0] * 7, [0] * 7)).enabled(axis), (st.integers(0, 127), anything)),
    "abort_code": (lambda data: p.SdoFrame(0x80, 0, 0, data, None).abort_code,
                   (st.one_of(st.binary(max_size=6), non_bytes),)),
    "sdo_object": (lambda kind, index: p.SdoObject(index, 0, "x", kind, "-", "rw", ""),
                   (maybe(st.sampled_from("fBHIbhi")), maybe(u16))),
}


@pytest.mark.parametrize("name", sorted(HELPERS))
@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_public_helpers_given_anything_return_or_raise_protocol_error(name, data):
    function, strategies = HELPERS[name]
    try:
        function(*[data.draw(s) for s in strategies])
    except p.ProtocolError:
        pass


@pytest.mark.parametrize("call,error,match", [
    (lambda: p.cycle_delta(1.5, 0), p.FrameValueError, r"^cycle_delta: received16 = 1.5 is not"),
    (lambda: p.cycle_delta(70000, 0), p.FrameValueError, r"^cycle_delta: received16 = 70000 is "
                                                         r"outside 0..65535$"),
    (lambda: p.cycle_delta(1, None), p.FrameValueError, r"^cycle_delta: expected = None is not"),
    (lambda: p.unwrap_cycle16(1, "7"), p.FrameValueError, r"^unwrap_cycle16: reference = '7'"),
    (lambda: p.cycle16(2.0), p.FrameValueError, r"^cycle16: cycle = 2.0 is not an integer"),
    (lambda: p.unpack_value(None, b"\0" * 4), p.FrameValueError, r"^SDO: object = None is not"),
    (lambda: p.unpack_value(p.JOINT_OBJECTS[1], [0, 0, 0, 0]), p.FrameValueError,
     r"^SDO kp_nm_per_rad: data is list .*, expected bytes"),
    (lambda: p.unpack_value(p.JOINT_OBJECTS[1], b"\0" * 3), p.FrameLengthError,
     r"^SDO kp_nm_per_rad: 3 data bytes, expected 4..4$"),
    (lambda: p.float32(1e300), p.FrameValueError, r"^float32: value = 1e\+300 is outside the "
                                                  r"float32 range"),
    (lambda: p.float32(math.nan), p.FrameValueError, r"^float32: value = nan is not a finite"),
    (lambda: p.float32("1"), p.FrameValueError, r"^float32: value = '1' is not a number"),
    (lambda: p.abort_name("x"), p.FrameValueError, r"^abort_name: code = 'x' is not an integer"),
    (lambda: p.abort_name(-1), p.FrameValueError, r"^abort_name: code = -1 is outside"),
    (lambda: p.SdoFrame(0x80, 0, 0, b"\0", None).abort_code, p.FrameLengthError,
     r"^SDO abort code: 1 data bytes, expected 4$"),
    (lambda: p.SdoFrame(0x80, 0, 0, None, None).abort_code, p.FrameValueError,
     r"^SDO abort code: data is NoneType None, expected bytes"),
    (lambda: p.decode_command(_command()).enabled(0), p.FrameValueError,
     r"^COMMAND: axis = 0 is outside 1..7$"),
    (lambda: p.SdoObject(0x2000, 9, "x", "d", "-", "rw", ""), p.FrameValueError,
     r"^SDO object x: kind = 'd' is not an expedited type"),
    (lambda: p.position_to_wire("1"), p.FrameValueError, r"^position_to_wire: q_rad = '1' is not"),
])
def test_public_helpers_refuse_non_conforming_input(call, error, match):
    with pytest.raises(error, match=match):
        call()


def test_helpers_keep_their_results_on_conforming_input():
    assert p.cycle16(-1) == 0xFFFF and p.unwrap_cycle16(0xFFFF, 0) == -1
    assert p.cycle_delta(3, -1) == 4          # the controller's cycle before the first
    assert p.float32(0.1) == struct.unpack("<f", struct.pack("<f", 0.1))[0]
    assert p.float32(3.4028235e38) == p.FLOAT32_MAX
    assert p.unpack_value(p.JOINT_OBJECTS[0], b"\x0a\x00") == 10
    np = pytest.importorskip("numpy")
    assert p.decode_sync(p.encode_sync(np.uint32(7))) == 7
    assert p.decode_command(p.encode_command(np.int64(1), 1, 1, np.zeros(7), np.full(7, 1.5))) \
        .gravity_nm == (1.5,) * 7


# --- cycle counters -----------------------------------------------------------------

@pytest.mark.parametrize("received,expected,delta", [
    (0, 0, 0), (5, 65536 + 5, 0), (65535, 65536, -1), (0, 65535, 1), (1, 65535, 2),
    (32767, 0, 32767), (32768, 0, -32768), (0, 32768, -32768), (100, 2 ** 32 - 1, 101),
])
def test_cycle_delta_table(received, expected, delta):
    assert p.cycle_delta(received, expected) == delta


@given(st.integers(0, 2 ** 40), st.integers(-32768, 32767))
def test_cycle_delta_and_unwrap_invert_the_truncation(expected, delta):
    received = p.cycle16(expected + delta)
    assert p.cycle_delta(received, expected) == delta
    if expected + delta >= 0:
        assert p.unwrap_cycle16(received, expected) == expected + delta


@pytest.mark.parametrize("cycle", [0, 1, 65535, 65536, 65537, 2 ** 32 - 1])
def test_cycle_counter_wraps_in_every_cyclic_frame(cycle):
    low = cycle & 0xFFFF
    assert p.decode_sync(p.encode_sync(cycle)) == cycle
    assert p.decode_command(p.encode_command(cycle, 1, 0, [0.0] * 7, [0.0] * 7)).cycle16 == low
    assert p.decode_status(p.encode_status(cycle, 2, 0, 0, 0, 0)).cycle16 == low
    assert p.decode_sensors(p.encode_sensors(cycle, 0, 0, 0, 0)).cycle16 == low
    assert p.decode_motor_torque(p.encode_motor_torque(cycle, 0, 0, 0)).cycle16 == low
    assert p.decode_emcy(p.encode_emcy(p.EmcyCode.NO_ERROR, 0, cycle)).cycle16 == low
    assert p.unwrap_cycle16(low, cycle) == cycle


def test_cycle_tables_for_the_bus_budget():
    assert p.ROBOT_BUS_CYCLE == (("SYNC", 4, True, 1), ("COMMAND", 64, True, 1),
                                 ("STATUS", 12, True, 7))
    assert p.PLANT_BUS_CYCLE == (("SENSORS", 16, True, 7), ("MOTOR_TORQUE", 8, True, 7))


# --- the DBC file -------------------------------------------------------------------

def _make_dbc():
    """tools/make_dbc.py as a module (registered first: its dataclasses look it up)."""
    if "make_dbc" not in sys.modules:
        spec = importlib.util.spec_from_file_location("make_dbc", ROOT / "tools" / "make_dbc.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules["make_dbc"] = module
        spec.loader.exec_module(module)
    return sys.modules["make_dbc"]


def test_committed_dbc_is_what_make_dbc_generates():
    assert DBC_PATH.read_bytes() == _make_dbc().render_dbc().encode(), \
        "robot_bus.dbc is out of date: run python tools/make_dbc.py"


def test_protocol_doc_tables_are_what_make_dbc_generates():
    doc = ROOT / "docs" / "protocol.md"
    text = doc.read_text()
    assert _make_dbc().render_doc(text) == text, \
        "docs/protocol.md is out of date: run python tools/make_dbc.py"
    for obj in p.JOINT_OBJECTS:
        assert f"`{obj.name}`" in text
    for code in list(p.SdoAbort) + list(p.EmcyCode):
        assert code.name in text


@pytest.fixture(scope="module")
def db():
    require(cantools is not None, "cantools is needed to check the DBC (pip install cantools)")
    return cantools.database.load_file(str(DBC_PATH))


def test_dbc_has_every_frame_of_the_protocol_and_nothing_else(db):
    ids = accepted_ids()
    assert {m.frame_id for m in db.messages} == set(ids)
    for m in db.messages:
        kind = p.classify(m.frame_id)
        assert m.is_fd == kind.fd, m.name
        assert m.length == kind.length, m.name
        assert not m.is_extended_frame
        assert db.get_message_by_frame_id(m.frame_id).is_fd == p.classify(m.frame_id).fd


def _decode(db, cob_id, data):
    return db.get_message_by_frame_id(cob_id).decode(data, decode_choices=False)


def _check_both_ways(db, cob_id, data, expected):
    """cantools decodes the codec's ``data`` to ``expected`` (physical values, exactly),
    and cantools encodes ``expected`` to the same bytes."""
    got = _decode(db, cob_id, data)
    assert got == expected
    assert db.get_message_by_frame_id(cob_id).encode(expected) == bytes(data)


@settings(max_examples=100, deadline=None)
@given(cycles)
def test_cantools_sync(db, cycle):
    data = p.encode_sync(cycle)
    _check_both_ways(db, p.SYNC_ID, data, {"cycle": cycle})


@settings(max_examples=100, deadline=None)
@given(cycles, st.sampled_from(p.CommandMode), st.integers(0, 127), axes7(raw32), axes7(raw16),
       axes7(raw16))
def test_cantools_command(db, cycle, mode, mask, q_raw, g_raw, v_raw):
    data = p.encode_command(cycle, mode, mask, [r * POS for r in q_raw], [r * BUS for r in g_raw],
                            [r * p.VELOCITY_LSB_RAD_PER_S for r in v_raw])
    c = p.decode_command(data)
    expected = {"cycle16": c.cycle16, "mode": int(c.mode)}
    for a in p.JOINT_NODE_IDS:
        expected[f"enable_{a}"] = int(c.enabled(a))
    for a in p.JOINT_NODE_IDS:
        expected[f"q2d_{a}"] = c.q2d_rad[a - 1]
        expected[f"gravity_{a}"] = c.gravity_nm[a - 1]
        expected[f"q2d_dot_{a}"] = c.q2d_dot_rad_per_s[a - 1]
    _check_both_ways(db, p.COMMAND_ID, data, expected)
    back = p.decode_command(db.get_message_by_frame_id(p.COMMAND_ID).encode(expected))
    assert back == c


@pytest.mark.parametrize("node", p.JOINT_NODE_IDS)
@settings(max_examples=30, deadline=None)
@given(cycles, st.sampled_from(p.JointState), u8, raw32, raw16, raw16)
def test_cantools_status(db, node, cycle, state, flags, q2, tau, tau_m):
    data = p.encode_status(cycle, state, flags, q2 * POS, tau * BUS, tau_m * BUS)
    s = p.decode_status(data)
    expected = {"cycle16": s.cycle16, "state": int(s.state), "flags": s.flags, "q2": s.q2_rad,
                "tau": s.tau_nm, "tau_m": s.tau_m_nm}
    _check_both_ways(db, p.STATUS_BASE + node, data, expected)
    assert p.decode(p.STATUS_BASE + node,
                    db.get_message_by_frame_id(p.STATUS_BASE + node).encode(expected))[1] == s


@pytest.mark.parametrize("node", p.JOINT_NODE_IDS)
@settings(max_examples=30, deadline=None)
@given(cycles, st.integers(0, 3), raw32, raw32, raw32)
def test_cantools_sensors(db, node, cycle, status, q1, q2, tau):
    data = p.encode_sensors(cycle, status, q1 * POS, q2 * POS, tau * PLANT)
    s = p.decode_sensors(data)
    expected = {"cycle16": s.cycle16,
                "brake_engaged": int(bool(s.status & p.SensorStatus.BRAKE_ENGAGED)),
                "torque_held": int(bool(s.status & p.SensorStatus.TORQUE_HELD)),
                "q1": s.q1_rad, "q2": s.q2_rad, "tau": s.tau_nm}
    _check_both_ways(db, p.SENSORS_BASE + node, data, expected)
    assert p.decode(p.SENSORS_BASE + node,
                    db.get_message_by_frame_id(p.SENSORS_BASE + node).encode(expected))[1] == s


@pytest.mark.parametrize("node", p.JOINT_NODE_IDS)
@settings(max_examples=30, deadline=None)
@given(cycles, u8, st.integers(0, 1), raw32)
def test_cantools_motor_torque(db, node, cycle, flags, control, tau):
    data = p.encode_motor_torque(cycle, flags, control, tau * PLANT)
    m = p.decode_motor_torque(data)
    expected = {"cycle16": m.cycle16, "flags": m.flags, "brake": int(m.brake), "tau_m": m.tau_m_nm}
    _check_both_ways(db, p.MOTOR_TORQUE_BASE + node, data, expected)
    cob = p.MOTOR_TORQUE_BASE + node
    assert p.decode(cob, db.get_message_by_frame_id(cob).encode(expected))[1] == m


@pytest.mark.parametrize("node", SERVICE_NODES)
@settings(max_examples=30, deadline=None)
@given(st.sampled_from(p.EmcyCode), st.sampled_from(p.JointState), cycles, u16)
def test_cantools_emcy(db, node, code, state, cycle, detail):
    data = p.encode_emcy(code, state, cycle, detail)
    e = p.decode_emcy(data)
    expected = {"error_code": int(e.code), "error_register": e.error_register,
                "node_state": e.node_state, "cycle16": e.cycle16, "detail": e.detail}
    _check_both_ways(db, p.EMCY_BASE + node, data, expected)
    cob = p.EMCY_BASE + node
    assert p.decode(cob, db.get_message_by_frame_id(cob).encode(expected))[1] == e


@pytest.mark.parametrize("node", SERVICE_NODES)
def test_cantools_heartbeat(db, node):
    for state in p.NmtState:
        data = p.encode_heartbeat(state)
        _check_both_ways(db, p.HEARTBEAT_BASE + node, data, {"state": int(state)})
        cob = p.HEARTBEAT_BASE + node
        assert p.decode(cob, db.get_message_by_frame_id(cob).encode({"state": int(state)}))[1] == state


def test_cantools_nmt(db):
    for command in p.NmtCommand:
        for node in (0, *SERVICE_NODES):
            data = p.encode_nmt(command, node)
            _check_both_ways(db, p.NMT_ID, data, {"command": int(command), "node_id": node})


_SDO_DATA_SIGNAL = {0x23: "download_u32", 0x2B: "download_u16", 0x2F: "download_u8",
                    0x43: "upload_u32", 0x4B: "upload_u16", 0x4F: "upload_u8",
                    0x80: "abort_code"}


def _sdo_expected(frame):
    expected = {"command": frame.command, "index": frame.index, "subindex": frame.subindex}
    signal = _SDO_DATA_SIGNAL.get(frame.command)
    if signal:
        n = 4 if frame.command == 0x80 else frame.size
        expected[signal] = int.from_bytes(frame.data[:n], "little")
    return expected


@pytest.mark.parametrize("node", p.JOINT_NODE_IDS)
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_cantools_sdo(db, node, data):
    obj = data.draw(st.sampled_from(p.JOINT_OBJECTS))
    value = data.draw(_object_values(obj))
    abort = data.draw(st.sampled_from(p.SdoAbort))
    frames = [
        (p.SDO_REQUEST_BASE, p.encode_sdo_download(obj, value)),
        (p.SDO_REQUEST_BASE, p.encode_sdo_upload_request(obj)),
        (p.SDO_RESPONSE_BASE, p.encode_sdo_upload_response(obj, value)),
        (p.SDO_RESPONSE_BASE, p.encode_sdo_download_response(obj.index, obj.subindex)),
        (p.SDO_RESPONSE_BASE, p.encode_sdo_abort(obj.index, obj.subindex, abort)),
        (p.SDO_REQUEST_BASE, p.encode_sdo_abort(obj.index, obj.subindex, abort)),
    ]
    for base, payload in frames:
        frame = p.decode_sdo(payload)
        expected = _sdo_expected(frame)
        _check_both_ways(db, base + node, payload, expected)
        back = p.decode(base + node, db.get_message_by_frame_id(base + node).encode(expected))[1]
        assert back == frame


@pytest.mark.parametrize("node", [1, 7])
def test_cantools_decodes_the_invalid_marker_as_the_raw_minimum_times_the_factor(db, node):
    data = p.encode_status(70000, p.JointState.BRAKED, 2, math.nan, math.inf, -3.0)
    s = p.decode_status(data)
    message = db.get_message_by_frame_id(p.STATUS_BASE + node)
    got = _decode(db, p.STATUS_BASE + node, data)
    q2, tau = message.get_signal_by_name("q2"), message.get_signal_by_name("tau")
    # the DBC's lowest raw value is the codec's marker, and cantools reads it as MIN * factor
    assert round(q2.minimum / q2.scale) == s.q2_raw == p.INVALID_INT32
    assert round(tau.minimum / tau.scale) == s.tau_raw == p.INVALID_INT16
    assert got["q2"] == p.INVALID_INT32 * POS == -128.0
    assert got["tau"] == p.INVALID_INT16 * BUS == -327.68
    assert got["tau_m"] == s.tau_m_nm == -3.0
    assert math.isnan(s.q2_rad) and math.isnan(s.tau_nm)
    # and a peer that encodes MIN * factor with cantools sends the marker
    back = message.encode({**got, "state": int(p.JointState.BRAKED)})
    assert back == data and p.decode_status(back) == s


def test_cantools_decodes_an_invalid_sensor_reading_as_the_raw_minimum(db):
    data = p.encode_sensors(5, 0, 0.25, math.nan, 1e9)
    got = _decode(db, p.SENSORS_BASE + 3, data)
    assert got["q2"] == p.INVALID_INT32 * POS and got["q1"] == 0.25
    assert got["tau"] == p.INT32[1] * PLANT        # saturated, not the marker
    assert db.get_message_by_frame_id(p.SENSORS_BASE + 3).encode(got) == data


def test_dbc_enumerations_match_the_codec(db):
    def choices(msg, sig):
        return {int(k): str(v) for k, v in
                db.get_message_by_name(msg).get_signal_by_name(sig).choices.items()}

    assert choices("STATUS_1", "state") == {int(e): e.name for e in p.JointState}
    assert choices("COMMAND", "mode") == {int(e): e.name for e in p.CommandMode}
    assert choices("NMT", "command") == {int(e): e.name for e in p.NmtCommand}
    assert choices("HEARTBEAT_1", "state") == {int(e): e.name for e in p.NmtState}
    assert choices("EMCY_PLANT", "error_code") == {int(e): e.name for e in p.EmcyCode}
    assert choices("SDO_RESPONSE_1", "abort_code") == {int(e): e.name for e in p.SdoAbort}
    assert choices("EMCY_7", "node_state") == {int(e): e.name for e in p.JointState}


def test_dbc_scales_units_and_ranges(db):
    status = db.get_message_by_name("STATUS_1")
    q2 = status.get_signal_by_name("q2")
    assert (q2.scale, q2.offset, q2.unit) == (POS, 0, "rad") and q2.is_signed
    # measurements: the values and, below them, the invalid marker
    assert (q2.minimum, q2.maximum) == (p.INVALID_INT32 * POS, p.POSITION_RANGE_RAD[1])
    tau = status.get_signal_by_name("tau")
    assert (tau.scale, tau.unit, tau.minimum, tau.maximum) == (BUS, "N m", p.INVALID_INT16 * BUS,
                                                              p.BUS_TORQUE_RANGE_NM[1])
    assert "-32768" in tau.comment and "invalid" in tau.comment
    # commands: the values only
    t = db.get_message_by_name("MOTOR_TORQUE_1").get_signal_by_name("tau_m")
    assert (t.scale, t.minimum, t.maximum) == (PLANT, *p.PLANT_TORQUE_RANGE_NM)
    q2d = db.get_message_by_name("COMMAND").get_signal_by_name("q2d_4")
    assert (q2d.minimum, q2d.maximum) == p.POSITION_RANGE_RAD
    for m in db.messages:
        if p.classify(m.frame_id).name in ("SYNC", "COMMAND", "STATUS", "SENSORS", "MOTOR_TORQUE"):
            assert m.cycle_time == 1, m.name


def test_candump_log_written_by_python_can_decodes_with_cantools(db, tmp_path):
    """The workflow of docs/protocol.md: a candump -L log (here written by python-can's
    CanutilsLogWriter) decoded by cantools' log reader with the DBC."""
    can = pytest.importorskip("can")
    from cantools import logreader

    frames = [
        (p.SYNC_ID, p.encode_sync(70000)),
        (p.COMMAND_ID, p.encode_command(70000, p.CommandMode.TRACK, 0x7F, [0.25] * 7, [-3.5] * 7)),
        (p.STATUS_BASE + 3, p.encode_status(70000, p.JointState.OPERATIONAL, 1, -0.5, 12.34, -7.0)),
        (p.SENSORS_BASE + 7, p.encode_sensors(70000, 1, 0.125, 0.0625, -100.0)),
        (p.MOTOR_TORQUE_BASE + 1, p.encode_motor_torque(70000, 4, 1, 55.5)),
        (p.HEARTBEAT_BASE + p.PLANT_NODE_ID, p.encode_heartbeat(p.NmtState.OPERATIONAL)),
        (p.EMCY_BASE + 2, p.encode_emcy(p.EmcyCode.FRAME_STALE, p.JointState.HOLD, 70000, 0x182)),
    ]
    path = tmp_path / "capture.log"
    writer = can.CanutilsLogWriter(str(path), channel="vcan0")
    for i, (cob_id, data) in enumerate(frames):
        fd = p.classify(cob_id).fd
        writer.on_message_received(can.Message(timestamp=1.0 + i * 1e-4, arbitration_id=cob_id,
                                               data=data, is_extended_id=False, is_fd=fd,
                                               bitrate_switch=fd))
    writer.stop()
    with open(path) as f:
        parsed = [frame for _line, frame in logreader.Parser(f).iterlines() if frame]
    assert [(fr.frame_id, bytes(fr.data)) for fr in parsed] == frames
    for fr, (cob_id, data) in zip(parsed, frames):
        assert db.decode_message(fr.frame_id, fr.data, decode_choices=False) == \
            _decode(db, cob_id, data)
    status = db.decode_message(p.STATUS_BASE + 3, frames[2][1])
    assert status["state"] == "OPERATIONAL" and status["tau"] == 12.34 and status["q2"] == -0.5


def test_protocol_md_states_the_default_buses_the_code_uses():
    """A foreign node finds the buses from the document: the defaults it states are the
    transport's."""
    from pathlib import Path
    from robot_bus.transport import SOCKETCAN_DEFAULT_CHANNELS, UDP_DEFAULT_GROUPS, UDP_DEFAULT_PORTS
    text = " ".join((Path(__file__).resolve().parents[1] / "docs" / "protocol.md")
                    .read_text().split())
    assert (f"the robot bus is {SOCKETCAN_DEFAULT_CHANNELS['robot']} and the plant bus "
            f"{SOCKETCAN_DEFAULT_CHANNELS['plant']}") in text
    assert (f"the robot bus on group {UDP_DEFAULT_GROUPS['robot']}, UDP port "
            f"{UDP_DEFAULT_PORTS['robot']}, the plant bus on {UDP_DEFAULT_GROUPS['plant']}, "
            f"port {UDP_DEFAULT_PORTS['plant']}") in text


def test_dbc_writes_binary_scales_and_ranges_exactly_and_decimal_ones_as_meant():
    """Every position signal's scale is 2**-24 and the DBC says so to the last digit, so
    a tool that reads decimals exactly (not just back to the same double) gets the
    codec's LSB; a decimal scale (0.01 N m) stays the decimal it means."""
    from decimal import Decimal
    import re
    text = DBC_PATH.read_text()
    numbers = re.findall(r"^ SG_ .*?\(([^,]+),([^)]+)\) \[([^|]+)\|([^\]]+)\]", text, re.M)
    assert numbers
    scales = {s for s, *_ in numbers}
    assert "5.9604644775390625e-08" in scales and Decimal("5.9604644775390625e-08") == \
        Decimal(2) ** -24 == Decimal(p.POSITION_LSB_RAD)
    assert "1.52587890625e-05" in scales and "0.01" in scales
    for row in numbers:
        for token in row:
            x = float(token)
            numerator, _ = x.as_integer_ratio()
            if abs(numerator).bit_length() <= 32:      # a binary fraction of a raw count
                assert Decimal(token) == Decimal(x), (token, row)
