"""Hostile frames against every node and every decoder (tools/fuzz_nodes.py).

A bounded part of the fuzz campaign: each node (joint DSP, plant, robot
controller) gets 20,000 frames from each generator (random, mutated valid,
adversarial) in lockstep and real time, with every invariant checked after
every call; Hypothesis picks short sequences and the moment they come; the
nine nodes run in one process with a hostile tenth node on both buses; and a
short fuzz runs against the C kernel built with ASan/UBSan.

A failure names the broken invariant, the node code's line, and a replay file:
``python tools/fuzz_nodes.py --replay FILE --minimize`` shrinks it.
"""
import os

# before numpy loads: a multi-threaded OpenBLAS on a busy 2-core host makes gain
# validation a thousand times slower
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import importlib.util  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from conftest import require  # noqa: E402
from robot_bus import protocol as p  # noqa: E402

TOOL = Path(__file__).resolve().parents[1] / "tools" / "fuzz_nodes.py"
FRAMES_PER_GENERATOR = 20_000


def _load_tool():
    spec = importlib.util.spec_from_file_location("fuzz_nodes", TOOL)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod       # dataclasses look the module up
    spec.loader.exec_module(mod)
    return mod


fz = _load_tool()


_SESSIONS: list = []


def _sessions() -> list:
    """Valid traffic: one short recorded run per pacing (recorded once)."""
    if not _SESSIONS:
        _SESSIONS.extend(fz.record_session(fz.session_config(0.4, pacing))
                         for pacing in ("lockstep", "realtime"))
    return _SESSIONS


@pytest.fixture(scope="module")
def sessions():
    return _sessions()


@pytest.fixture(scope="module")
def session_file(sessions, tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz") / "sessions.json"
    fz.save_session(sessions, path)
    return path


def _explain(result) -> str:
    lines = [f"{len(result.distinct)} distinct invariant violation(s):"]
    for v in result.distinct.values():
        lines.append(f"- {v.line()}\n  seed {v.seed}, {v.generator} episode {v.episode}, frame "
                     f"{v.frame_index}, replay: python tools/fuzz_nodes.py --replay {v.replay_file}")
    return "\n".join(lines)


# --- the generators, 20,000 frames per node and generator ----------------------------------

@pytest.mark.parametrize("generator", fz.GENERATORS)
@pytest.mark.parametrize("kind", fz.KINDS)
def test_no_frame_breaks_a_node(kind, generator, sessions, tmp_path):
    result = fz.fuzz(sessions, [kind], [generator], FRAMES_PER_GENERATOR, seed=1,
                     out_dir=tmp_path)
    st_ = result.stats[kind]
    assert st_.frames >= FRAMES_PER_GENERATOR
    assert st_.by_source[generator] > 0 and st_.by_source["genuine"] > 0
    assert set(st_.pacings) == {"lockstep", "realtime"}
    if kind == "joint":
        assert set(st_.variants) == {"fixed", "float"}
    assert not result.violations, _explain(result)


# --- the decoders ----------------------------------------------------------------------------

COB_IDS = st.one_of(st.integers(0, 0x7FF), st.sampled_from(fz.OUT_OF_RANGE_IDS))
DECODERS = (p.decode_sync, p.decode_command, p.decode_status, p.decode_sensors,
            p.decode_motor_torque, p.decode_nmt, p.decode_heartbeat, p.decode_emcy,
            p.decode_sdo)


@settings(max_examples=400, deadline=None)
@given(cob=COB_IDS, data=st.binary(max_size=72))
def test_decode_refuses_with_a_protocol_error_or_returns_a_sound_frame(cob, data):
    assert fz.check_decoder(cob, data) is None


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=72), kind=st.sampled_from(("bytes", "bytearray", "memoryview")))
def test_every_decoder_takes_any_bytes(data, kind):
    payload = {"bytes": bytes, "bytearray": bytearray, "memoryview": memoryview}[kind](data)
    for decode in DECODERS:
        try:
            decode(payload)
        except p.ProtocolError:
            pass


def _valid_frames(session):
    frames = []
    for name in ("plant", "joint-3", "robot-controller"):
        frames += [(c, d) for _r, c, d, _t in fz.session_inputs(session, name)]
    return frames


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_decoders_on_mutated_valid_frames(data):
    frames = _valid_frames(_sessions()[0])
    cob, payload = data.draw(st.sampled_from(frames))
    how = data.draw(st.sampled_from(("flip", "truncate", "extend", "extreme")))
    b = bytearray(payload)
    if how == "flip" and b:
        i = data.draw(st.integers(0, len(b) * 8 - 1))
        b[i // 8] ^= 1 << (i % 8)
    elif how == "truncate":
        b = b[:data.draw(st.integers(0, len(b)))]
    elif how == "extend":
        b += data.draw(st.binary(min_size=1, max_size=64))
    elif len(b) >= 4:
        off = data.draw(st.integers(0, len(b) - 4))
        b[off:off + 4] = data.draw(st.sampled_from((b"\x00\x00\x00\x80", b"\xff\xff\xff\x7f",
                                                    b"\x00\x80\x00\x80", b"\xff\xff\xff\xff")))
    assert fz.check_decoder(cob, bytes(b)) is None


# --- short sequences chosen by Hypothesis ------------------------------------------------

def _frame_strategy(kind):
    ids = {"joint": [p.NMT_ID, p.COMMAND_ID, p.SDO_REQUEST_BASE + 1, p.SENSORS_BASE + 1,
                     p.MOTOR_TORQUE_BASE + 1, p.SYNC_ID],
           "plant": [p.NMT_ID, p.SYNC_ID, p.MOTOR_TORQUE_BASE, p.MOTOR_TORQUE_BASE + 1,
                     p.MOTOR_TORQUE_BASE + 7, p.MOTOR_TORQUE_BASE + 8, p.MOTOR_TORQUE_BASE + 0x7F],
           "controller": [p.STATUS_BASE + 1, p.STATUS_BASE + 7, p.HEARTBEAT_BASE + 3,
                          p.HEARTBEAT_BASE + p.PLANT_NODE_ID, p.EMCY_BASE + 2,
                          p.SDO_RESPONSE_BASE + 4, p.SYNC_ID, p.COMMAND_ID]}[kind]
    cob = st.one_of(st.sampled_from(ids), st.integers(0, 0x7FF))
    length = st.one_of(st.sampled_from((1, 2, 4, 8, 12, 16, 48)), st.integers(0, 64))
    role = st.sampled_from(("robot", "plant"))
    return st.tuples(role, cob, length.flatmap(lambda n: st.binary(min_size=n, max_size=n)))


def _sequence_test(kind):
    @settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(frames=st.lists(_frame_strategy(kind), min_size=1, max_size=10),
           at=st.integers(0, 800), axis=st.integers(1, 7), which=st.integers(0, 1))
    def check(frames, at, axis, which):
        violations = fz.run_sequence(kind, _sessions()[which], frames, at, axis=axis,
                                     variant=fz.VARIANTS[at % 2])
        assert not violations, "\n".join(v.line() for v in violations)
    return check


test_short_hostile_sequences_joint = _sequence_test("joint")
test_short_hostile_sequences_plant = _sequence_test("plant")
test_short_hostile_sequences_controller = _sequence_test("controller")


# --- the nine nodes and a hostile tenth, closed loop ----------------------------------------

def _tracking_error(trace):
    return np.nanmax(np.abs(trace["q2d_rad"] - trace["q2_rad"]), axis=0)


def _closed_loop_summary(nodes, hostile) -> str:
    lines = [f"the hostile sender sent {hostile.sent} frames"]
    for name, node in nodes.items():
        c = node.counters
        lines.append(f"  {name}: exit {node.exit_code}, cycles {c.cycles}, state "
                     f"{getattr(getattr(node, 'state', None), 'name', '-')}, failure "
                     f"{node.failure!r}, rejected {dict(sorted(c.rejected_by_reason.items()))}")
    return "\n".join(lines)


@pytest.fixture(scope="module")
def undisturbed():
    cfg = fz.session_config(0.4, "lockstep")
    nodes, _ = fz.closed_loop_run(cfg)
    assert all(n.exit_code == 0 for n in nodes.values())
    from robot_emu.wiring import trace_from_nodes
    return cfg, _tracking_error(trace_from_nodes(nodes, cfg.period_s))


def _hostile_run(cfg, sessions, roles):
    from robot_emu.wiring import trace_from_nodes
    nodes, hostile = fz.closed_loop_run(cfg, sessions[0], rate_hz=400.0, seed=7, roles=roles)
    summary = _closed_loop_summary(nodes, hostile)
    assert hostile.sent >= 100, summary
    for node in nodes.values():               # it neither stopped nor froze
        assert node.exit_code == 0 and node.failure is None, summary
        # a forged SYNC for the cycle after the master's last cannot be told from the
        # master's own: the plant and the joints may run that one cycle more
        assert cfg.n_cycles <= node.counters.cycles <= cfg.n_cycles + 1, summary
    return _tracking_error(trace_from_nodes(nodes, cfg.period_s)), summary


def test_a_hostile_sender_on_the_robot_bus_changes_nothing(sessions, undisturbed):
    """The fieldbus, where anyone's tools are: forged and mangled frames of every kind,
    with the live cycle numbers, do not move the robot."""
    cfg, ref = undisturbed
    got, summary = _hostile_run(cfg, sessions, ("robot",))
    assert np.all(np.abs(got - ref) <= 1e-4), f"tracking error per axis {got} against {ref}\n{summary}"


def test_a_hostile_sender_on_both_buses_stops_and_freezes_nothing(sessions, undisturbed):
    """The plant bus too (the wiring inside each joint): a well-formed torque for the live
    cycle that comes before the joint's own cannot be told from it and acts for that
    cycle, saturated at the drive's peak; the robot keeps tracking all the same.  Each
    such cycle knocks an axis by a few mrad (a wrist axis: 176 N m for 1 ms), so the bound
    is absolute: the undisturbed error (with feed-forward well under 1 mrad) plus 25 mrad."""
    cfg, ref = undisturbed
    got, summary = _hostile_run(cfg, sessions, ("robot", "plant"))
    assert np.all(got <= ref + 0.025), f"tracking error per axis {got} against {ref}\n{summary}"


# --- the C kernel under ASan and UBSan -----------------------------------------------------

def test_fuzz_against_the_kernel_built_with_address_and_ub_sanitizers(session_file, tmp_path):
    try:
        fz.build_sanitized_kernel(tmp_path / "probe")
        fz.sanitizer_env(tmp_path / "probe")
        missing = None
    except RuntimeError as exc:
        missing = str(exc)
    require(missing is None or "sanitize" not in missing and "asan" not in missing,
            f"compiler lacks sanitizer runtimes: {missing}")
    assert missing is None, missing
    r = subprocess.run([sys.executable, str(TOOL), "--asan", "--nodes", "joint",
                        "--frames-per-node", "3000", "--session", str(session_file),
                        "--out", str(tmp_path / "out"), "--json"],
                       capture_output=True, text=True, timeout=600)
    assert "asan: fuzzing against" in r.stderr, r.stderr[-2000:]
    assert "runtime error" not in r.stderr and "AddressSanitizer" not in r.stderr, r.stderr[-4000:]
    doc = json.loads(r.stdout)
    joint = doc["nodes"]["joint"]
    assert joint["frames"] >= 3000 and set(joint["variants"]) == {"fixed", "float"}
    assert r.returncode == 0, "\n".join(
        f"- {v['node']}: {v['invariant']} at {v['where']}: {v['message']}"
        for v in doc["distinct_violations"]) or r.stderr[-2000:]
