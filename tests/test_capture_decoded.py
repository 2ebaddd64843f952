"""Decoded channels (robot_bus.capture.decoded): joint states, set-points and bus
statistics per cycle, against the nodes' own records of the same run, an
independent count of the raw frames, the bus-time model, and synthetic streams
with dropped, late, stale and malformed frames."""
from __future__ import annotations

import math
import random
from collections import defaultdict

import numpy as np
import pytest

from conftest import short_run
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from robot_bus import protocol as p
from robot_bus.bustime import BusTiming, frame_time_s, plant_bus_budget, robot_bus_budget
from robot_bus.capture import CaptureError, CapturedFrame
from robot_bus.capture.decoded import (BUS_STATS_TOPIC, JOINT_STATES_TOPIC, JOINT_STATUS_TOPIC,
                                       MOTOR_STATES_TOPIC, SET_POINTS_TOPIC, CycleDecoder)
from robot_bus.transport import bus_config
from robot_emu.capture_run import record_in_process
from robot_emu.wiring import RunConfig, node_trace_arrays

N = p.N_AXES
ROLES = {"robot_bus": "robot", "plant_bus": "plant"}


def short_config(duration_s: float = 0.25) -> RunConfig:
    return short_run(duration_s, 0.05, 0.15, bus=bus_config("virtual"))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    cfg = short_config()
    path, reports, nodes = record_in_process(cfg, tmp_path_factory.mktemp("dec") / "run.mcap")
    assert all(r["exit_code"] == 0 for r in reports.values()), reports
    # everything in the file, decoded by mcap_ros2 through the plain mcap reader
    topics = defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, obj in reader.iter_decoded_messages(log_time_order=True):
            topics[channel.topic].append((message.log_time, obj))
    return cfg, nodes, topics


def cycles_by_time(topics, channel: str) -> dict[int, int]:
    """log time -> cycle, from the bus statistics of one channel."""
    return {t: m.cycle for t, m in topics[BUS_STATS_TOPIC] if m.channel == channel}


def by_cycle(messages, cycle_of: dict[int, int]) -> dict[int, object]:
    return {cycle_of[t]: m for t, m in messages}


def test_joint_and_motor_states_equal_the_plant_and_joint_records_exactly(run):
    cfg, nodes, topics = run
    plant = node_trace_arrays(nodes["plant"])
    cycle_of = cycles_by_time(topics, "plant_bus")
    js = by_cycle(topics[JOINT_STATES_TOPIC], cycle_of)
    ms = by_cycle(topics[MOTOR_STATES_TOPIC], cycle_of)
    assert sorted(js) == plant["cycle"].tolist() == list(range(cfg.n_cycles))
    q2 = np.array([js[k].position for k in sorted(js)])
    tau = np.array([js[k].effort for k in sorted(js)])
    q1 = np.array([ms[k].position for k in sorted(ms)])
    # the plant records what it put on the wire (decoded by the codec): Q7.24 rad, Q15.16 N m
    assert np.array_equal(q2, plant["q2_meas_rad"])
    assert np.array_equal(tau, plant["tau_meas_nm"])
    assert np.array_equal(q1, plant["q1_meas_rad"])
    assert js[0].name == [f"joint_{a}" for a in range(1, N + 1)] and js[0].velocity == []
    # the arm moved: not a trivially equal standstill
    assert np.all(np.abs(q2[-1, :] - q2[0, :]) > 0.05)
    # motor torque command: what each joint computed, as MOTOR_TORQUE carries it (Q15.16)
    for a in range(1, N + 1):
        joint = node_trace_arrays(nodes[f"joint-{a}"])
        for k, tau_m in zip(joint["cycle"].tolist(), joint["tau_m_nm"].tolist()):
            wire = p.plant_torque_to_wire(tau_m) * p.PLANT_TORQUE_LSB_NM
            assert ms[k].effort[a - 1] == wire, (k, a)
    # every cycle's axes all present: no NaN
    assert not np.isnan(q2).any() and not np.isnan(q1).any()


def test_joint_status_and_set_points_equal_the_controllers_records(run):
    cfg, nodes, topics = run
    ctl = node_trace_arrays(nodes["robot-controller"])
    cycle_of = cycles_by_time(topics, "robot_bus")
    st = by_cycle(topics[JOINT_STATUS_TOPIC], cycle_of)
    sp = {m.cycle: (t, m) for t, m in topics[SET_POINTS_TOPIC]}
    cycles = ctl["cycle"].tolist()
    assert sorted(st) == sorted(sp) == cycles
    assert np.array_equal(np.array([st[k].position for k in cycles]), ctl["status_q2_rad"])
    assert np.array_equal(np.array([st[k].effort for k in cycles]), ctl["status_tau_nm"])
    assert np.array_equal(np.array([sp[k][1].q2d_rad for k in cycles]), ctl["q2d_rad"])
    assert np.array_equal(np.array([sp[k][1].gravity_nm for k in cycles]), ctl["gravity_nm"])
    assert {sp[k][1].mode for k in cycles} == {"TRACK"}
    assert {sp[k][1].enable_mask for k in cycles} == {0x7F}
    # set-points are stamped with their cycle's SYNC: the same time as that cycle's stats
    assert all(cycle_of[sp[k][0]] == k for k in cycles)


def raw_frames(topics, channel: str):
    """(log time, id, data, is_fd, brs) of one channel, from mcap_ros2's own decoding."""
    out = []
    for topic in (f"/{channel}/from_can_bus", f"/{channel}/from_can_bus_fd"):
        for t, m in topics.get(topic, []):
            is_fd = topic.endswith("_fd")
            out.append((t, m.id, bytes(m.data) if is_fd else bytes(m.data[:m.dlc]), is_fd,
                        "brs" in m.header.frame_id.split()))
    return sorted(out, key=lambda r: r[0])


def wire_time_s(rows) -> float:
    timing = BusTiming()
    return sum(frame_time_s(len(d), timing, fd=is_fd) for _t, _i, d, is_fd, _b in rows)


def test_bus_statistics_against_an_independent_count_and_the_bus_time_model(run):
    cfg, _nodes, topics = run
    stats = defaultdict(dict)
    for _t, m in topics[BUS_STATS_TOPIC]:
        stats[m.channel][m.cycle] = m
    assert sorted(stats["robot_bus"]) == sorted(stats["plant_bus"]) == list(range(cfg.n_cycles))
    robot = raw_frames(topics, "robot_bus")
    assert all(brs for _t, _i, _d, is_fd, brs in robot if is_fd)
    # robot bus: a cycle is every frame from its SYNC up to the next SYNC
    syncs = [(t, p.decode_sync(d)) for t, i, d, _f, _b in robot if i == p.SYNC_ID]
    bounds = [t for t, _k in syncs] + [math.inf]
    nine = 0
    for (start, k), end in zip(syncs, bounds[1:]):
        window = [r for r in robot if start <= r[0] < end]
        s = stats["robot_bus"][k]
        assert (s.frames, s.payload_bytes) == (len(window), sum(len(r[2]) for r in window)), k
        assert s.bus_time_us == pytest.approx(wire_time_s(window) * 1e6, rel=1e-12)
        assert s.load == pytest.approx(wire_time_s(window) / 1e-3, rel=1e-12)
        assert (s.expected_frames, s.missing_frames, s.undecodable_frames) == (9, 0, 0), k
        assert s.late_frames == s.stale_frames == 0
        if s.frames == 9:   # only the cyclic frames (no heartbeat in this cycle)
            nine += 1
            assert s.load == pytest.approx(robot_bus_budget().load_fraction, rel=1e-12)
            assert s.load == pytest.approx(0.6704, abs=1e-9)
        if end != math.inf:
            assert s.measured_period_us == pytest.approx((end - start) / 1e3)
        else:
            assert math.isnan(s.measured_period_us)
    assert nine > cfg.n_cycles // 4
    # plant bus: 7 SENSORS + 7 MOTOR_TORQUE a cycle, each carrying its cycle
    plant = raw_frames(topics, "plant_bus")
    per_cycle = defaultdict(list)
    for r in plant:
        per_cycle[int.from_bytes(r[2][:2], "little")].append(r)
    last = cfg.n_cycles - 1
    for k in range(cfg.n_cycles):
        s = stats["plant_bus"][k]
        assert s.frames == len(per_cycle[k])
        assert (s.expected_frames, s.missing_frames, s.undecodable_frames) == (14, 0, 0), k
        if k < last:
            assert s.frames == 14 and s.stale_frames == 0
            assert s.load == pytest.approx(plant_bus_budget().load_fraction, rel=1e-12)
    # after NMT STOP every joint sends one more (brake) MOTOR_TORQUE of the last cycle
    assert stats["plant_bus"][last].stale_frames == N


# --- synthetic streams -------------------------------------------------------------

def q2_of(k, a):
    return 0.1 * a + 1e-3 * k


def cycle_frames(k: int, t0_ns: int, *, drop=(), status_channel="robot_bus"):
    """The 23 cyclic frames of cycle k as the nodes send them; ``drop``: (kind, axis)."""
    out = []
    t = t0_ns

    def add(channel, ident, data, kind, axis=0):
        nonlocal t
        if (kind, axis) not in drop:
            out.append(CapturedFrame(t, channel, ident, data, True, bitrate_switch=True))
        t += 10_000

    add("robot_bus", p.SYNC_ID, p.encode_sync(k), "SYNC")
    add("robot_bus", p.COMMAND_ID, p.encode_command(
        k, p.CommandMode.TRACK, 0x7F, [q2_of(k, a) for a in range(N)], [a - 3.0 for a in range(N)]),
        "COMMAND")
    for a in range(N):
        add("plant_bus", p.SENSORS_BASE + a + 1,
            p.encode_sensors(k, 0, q2_of(k, a) + 1e-4, q2_of(k, a), 2.0 * a - 5 + 1e-3 * k),
            "SENSORS", a)
    for a in range(N):
        add("plant_bus", p.MOTOR_TORQUE_BASE + a + 1,
            p.encode_motor_torque(k, 0, 0, 1.5 * a - 2 + 1e-3 * k), "MOTOR_TORQUE", a)
        add(status_channel, p.STATUS_BASE + a + 1,
            p.encode_status(k, p.JointState.OPERATIONAL, 0, q2_of(k, a), 2.0 * a - 5, 1.5 * a - 2),
            "STATUS", a)
    return out


def decode_all(frames, roles=ROLES, **kw):
    d = CycleDecoder(roles, **kw)
    out = []
    for f in frames:
        out += d.feed(f)
    out += d.finish()
    return d, out


def stats_of(messages, channel):
    return {m["cycle"]: m for topic, _ty, _t, m in messages
            if topic == BUS_STATS_TOPIC and m["channel"] == channel}


def test_a_dropped_status_and_a_malformed_frame_are_counted_not_raised():
    frames = []
    for k in range(4):
        frames += cycle_frames(k, 1_000_000_000 + k * 1_000_000,
                               drop={("STATUS", 2)} if k == 1 else ())
    # a STATUS of axis 5 one byte short, in cycle 1 (after its SYNC, before cycle 2's)
    sync2 = next(i for i, f in enumerate(frames) if f.arbitration_id == p.SYNC_ID
                 and p.decode_sync(f.data) == 2)
    bad = CapturedFrame(frames[sync2 - 1].time_ns + 1, "robot_bus", p.STATUS_BASE + 5,
                        p.encode_status(1, p.JointState.OPERATIONAL, 0, 0.0, 0.0, 0.0)[:11], True,
                        bitrate_switch=True)
    frames.insert(sync2, bad)
    d, out = decode_all(frames)
    robot = stats_of(out, "robot_bus")
    assert sorted(robot) == [0, 1, 2, 3]
    assert (robot[1]["missing_frames"], robot[1]["undecodable_frames"], robot[1]["frames"]) == (1, 1, 9)
    assert all(robot[k]["missing_frames"] == robot[k]["undecodable_frames"] == 0 for k in (0, 2, 3))
    assert d.undecodable == 1
    # the missing axis is NaN in that cycle's joint status, the others are the wire values
    status = [m for topic, _ty, t, m in out if topic == JOINT_STATUS_TOPIC]
    assert len(status) == 4
    q2 = status[1]["position"]
    assert math.isnan(q2[2])
    for a in (0, 1, 3, 4, 5, 6):
        assert q2[a] == p.position_to_wire(q2_of(1, a)) * p.POSITION_LSB_RAD
    plant = stats_of(out, "plant_bus")
    assert all(plant[k]["missing_frames"] == 0 and plant[k]["frames"] == 14 for k in range(4))


def test_joint_states_are_the_wire_values_and_nan_where_an_axis_is_missing():
    frames = []
    for k in range(3):
        frames += cycle_frames(k, 2_000_000_000 + k * 1_000_000,
                               drop={("SENSORS", 6), ("MOTOR_TORQUE", 0)} if k == 2 else ())
    _d, out = decode_all(frames)
    js = [(t, m) for topic, _ty, t, m in out if topic == JOINT_STATES_TOPIC]
    ms = [m for topic, _ty, _t, m in out if topic == MOTOR_STATES_TOPIC]
    for k, ((t, m), motor) in enumerate(zip(js, ms)):
        # stamped with the cycle's first SENSORS
        first = next(f for f in frames if f.arbitration_id == p.SENSORS_BASE + 1
                     and p.decode_sensors(f.data).cycle16 == k)
        assert t == first.time_ns
        for a in range(N):
            if k == 2 and a == 6:
                assert math.isnan(m["position"][a]) and math.isnan(m["effort"][a])
                assert math.isnan(motor["position"][a])
                continue
            s = p.decode_sensors(p.encode_sensors(k, 0, q2_of(k, a) + 1e-4, q2_of(k, a),
                                                  2.0 * a - 5 + 1e-3 * k))
            assert (m["position"][a], m["effort"][a], motor["position"][a]) == (
                s.q2_rad, s.tau_nm, s.q1_rad)
        if k == 2:
            assert math.isnan(motor["effort"][0])
    assert stats_of(out, "plant_bus")[2]["missing_frames"] == 2


def test_a_late_frame_fills_its_cycle_and_an_older_one_is_stale():
    frames = cycle_frames(0, 0) + cycle_frames(1, 1_000_000) + cycle_frames(2, 2_000_000)
    # STATUS(1) of axis 2 arrives after SYNC(2): late, still cycle 1's
    late = next(i for i, f in enumerate(frames) if f.arbitration_id == p.STATUS_BASE + 2
                and f.data[:2] == (1).to_bytes(2, "little"))
    frame = frames.pop(late)
    sync2 = next(i for i, f in enumerate(frames) if f.arbitration_id == p.SYNC_ID
                 and f.data == p.encode_sync(2))
    frames.insert(sync2 + 1, frame._replace(time_ns=frames[sync2].time_ns + 1))
    # and a STATUS of cycle 0 repeated in cycle 3: too old to count
    frames += cycle_frames(3, 3_000_000)
    status0 = next(f for f in frames if f.arbitration_id == p.STATUS_BASE + 1)
    assert p.decode_status(status0.data).cycle16 == 0
    frames.append(status0._replace(time_ns=3_900_000))
    _d, out = decode_all(frames)
    robot = stats_of(out, "robot_bus")
    assert (robot[1]["missing_frames"], robot[1]["late_frames"], robot[1]["frames"]) == (0, 1, 8)
    assert robot[2]["frames"] == 10          # it arrived in cycle 2's window
    assert (robot[3]["stale_frames"], robot[3]["frames"], robot[3]["missing_frames"]) == (1, 10, 0)
    status1 = [m for topic, _ty, _t, m in out if topic == JOINT_STATUS_TOPIC][1]
    assert status1["position"][1] == p.position_to_wire(q2_of(1, 1)) * p.POSITION_LSB_RAD


def test_frames_late_by_several_cycles_fill_their_cycle_within_late_cycles():
    frames = []
    for k in range(8):
        frames += cycle_frames(k, k * 1_000_000)
    # STATUS(1) of axis 4 comes during cycle 5 (a real-time joint on a loaded host)
    i = next(i for i, f in enumerate(frames) if f.arbitration_id == p.STATUS_BASE + 4
             and p.decode_status(f.data).cycle16 == 1)
    late = frames.pop(i)
    j = next(j for j, f in enumerate(frames) if f.arbitration_id == p.SYNC_ID
             and p.decode_sync(f.data) == 5)
    frames.insert(j + 1, late._replace(time_ns=frames[j].time_ns + 1))
    # it arrives in the 4th cycle after its own: open with late_cycles >= 4
    for late_cycles, (missing, n_late, stale) in ((8, (0, 1, 0)), (4, (0, 1, 0)), (3, (1, 0, 1))):
        _d, out = decode_all(frames, late_cycles=late_cycles)
        robot = stats_of(out, "robot_bus")
        assert (robot[1]["missing_frames"], robot[1]["late_frames"], robot[5]["stale_frames"]) \
            == (missing, n_late, stale), late_cycles
        status1 = [m for topic, _ty, _t, m in out if topic == JOINT_STATUS_TOPIC][1]
        assert math.isnan(status1["position"][3]) == bool(missing)
        assert robot[5]["frames"] == 10
    # messages come in cycle order per topic whatever the grace
    _d, out = decode_all(frames)
    assert [m["cycle"] for topic, _ty, _t, m in out if topic == SET_POINTS_TOPIC] == list(range(8))


def test_cycle_counters_unwrap_across_the_16_bit_boundary():
    frames = []
    for i, k in enumerate(range(65534, 65538)):
        frames += cycle_frames(k, i * 1_000_000)
    _d, out = decode_all(frames)
    assert sorted(stats_of(out, "plant_bus")) == sorted(stats_of(out, "robot_bus")) \
        == [65534, 65535, 65536, 65537]
    assert [m["cycle"] for topic, _ty, _t, m in out if topic == SET_POINTS_TOPIC] \
        == [65534, 65535, 65536, 65537]
    assert all(s["missing_frames"] == 0 for s in stats_of(out, "plant_bus").values())


def test_one_shared_bus_and_an_unnamed_channel():
    # robot and plant on one bus: 23 frames expected per cycle, cut at SYNC
    frames = []
    for k in range(3):
        frames += [f._replace(channel="can0") for f in cycle_frames(k, k * 1_000_000)]
    _d, out = decode_all(frames, {"can0": "robot+plant"})
    s = stats_of(out, "can0")
    assert [(v["frames"], v["expected_frames"], v["missing_frames"]) for v in s.values()] \
        == [(23, 23, 0)] * 3
    assert s[0]["load"] == pytest.approx(robot_bus_budget().load_fraction
                                         + plant_bus_budget().load_fraction, rel=1e-12)
    # a channel the roles do not name expects the cyclic kinds it has carried
    _d, out = decode_all([f for f in frames if f.arbitration_id >= p.SENSORS_BASE
                          and f.arbitration_id < p.MOTOR_TORQUE_BASE], {})
    assert [(v["frames"], v["expected_frames"]) for v in stats_of(out, "can0").values()] \
        == [(7, 7)] * 3


def test_random_frames_never_raise_and_undecodable_counts_what_the_codec_refuses():
    rng = random.Random(4)
    ids = [p.SYNC_ID, p.COMMAND_ID, p.NMT_ID, 0x701, 0x581, 0x601, 0x081] + [
        base + a for base in (p.STATUS_BASE, p.SENSORS_BASE, p.MOTOR_TORQUE_BASE) for a in range(1, 8)]
    frames = []
    for k in range(20):
        frames += cycle_frames(k, k * 1_000_000)
    refused = 0
    noisy = []
    for f in frames:
        noisy.append(f)
        if rng.random() < 0.3:
            ident = rng.choice(ids + [rng.randrange(0x800), rng.randrange(1 << 29)])
            is_fd = rng.random() < 0.7
            # also lengths no controller sends (the writer refuses them, the decoder must not care)
            n = rng.choice((0, 1, 2, 4, 8, 12, 13, 16, 48, 64, 70) if is_fd else range(12))
            data = bytes(rng.randrange(256) for _ in range(n))
            ext = ident > 0x7FF or rng.random() < 0.05
            err, rtr = rng.random() < 0.05, (not is_fd) and rng.random() < 0.05
            g = CapturedFrame(f.time_ns + 1, rng.choice(("robot_bus", "plant_bus")), ident,
                              b"" if rtr else data, is_fd, ext, is_fd and rng.random() < 0.5,
                              False, err, rtr)
            noisy.append(g)
            if ext or err or rtr:
                refused += 1
            else:
                try:
                    p.decode(g.arbitration_id, g.data)
                except p.ProtocolError:
                    refused += 1
    d, out = decode_all(noisy)
    assert refused > 20
    assert d.undecodable == refused
    assert d.frames == len(noisy)
    # frames of the cycles are all in some cycle (none of them came before SYNC 0)
    total = sum(s["frames"] for topic, _ty, _t, s in out if topic == BUS_STATS_TOPIC)
    assert total == len(noisy)


def test_bad_roles_are_refused_by_name():
    with pytest.raises(CaptureError, match="role 'bus'.*robot, plant, robot\\+plant"):
        CycleDecoder({"vcan0": "bus"})
    with pytest.raises(CaptureError, match="period_s"):
        CycleDecoder({}, period_s=0)
    with pytest.raises(CaptureError, match="late_cycles"):
        CycleDecoder({}, late_cycles=-1)


# --- the fast CDR encoder of the decoded channels ----------------------------------

def sample_messages():
    from robot_bus.capture import ros2
    frames = []
    for k in range(2):
        frames += cycle_frames(k, k * 1_000_000, drop={("SENSORS", 3)})
    _d, out = decode_all(frames)
    yield from ((ty, m) for _topic, ty, _t, m in out)
    yield ros2.RECORDER_STATS_TYPE, {"header": ros2.header(123, "robot_bus"), "channel": "robot_bus",
                                     "frames": 2 ** 40, "interface_drops": 3, "rejected": 0}


def test_decoded_messages_encode_byte_for_byte_as_mcap_ros2_does():
    from mcap_ros2._dynamic import serialize_dynamic
    from robot_bus.capture import ros2
    seen = set()
    for type_name, msg in sample_messages():
        fast = ros2.encoder_for(type_name)
        assert isinstance(fast, ros2.FlatEncoder)
        reference = serialize_dynamic(type_name, ros2.DECODED_SCHEMAS[type_name])[type_name]
        assert fast(msg) == reference(msg), type_name
        seen.add(type_name)
        # other string and sequence lengths shift every later field's alignment
        for n in range(6):
            varied = dict(msg, header=dict(msg["header"], frame_id="x" * n))
            for key, value in msg.items():
                if isinstance(value, list):
                    varied[key] = (["j" * n] * n if value and isinstance(value[0], str)
                                   else [0.5 * i for i in range(n)])
                elif isinstance(value, str):
                    varied[key] = "m" * n
            assert fast(varied) == reference(varied), (type_name, n)
        # what the fast path does not take goes to mcap_ros2: missing fields get defaults
        assert fast({"header": msg["header"]}) == reference({"header": msg["header"]})
    assert seen == set(ros2.DECODED_SCHEMAS)
