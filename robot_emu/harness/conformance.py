"""Conformance of a joint DSP on the bus that the harness did not start.

The bench plays the robot controller and the plant toward one joint (a board,
or a node of your own) through a standard suite, frame by frame, in lockstep:
reset and boot-up, heartbeat, the object dictionary over SDO (reads, writes and the
abort codes of refusals), NMT, one STATUS and MOTOR_TORQUE per cycle with the
right cycle counter, the control response against the reference fixed-point
kernel, and the reactions docs/protocol.md promises to stale, duplicated,
missing and malformed frames and to a silent bus.

The control response is checked open loop: the joint gets the COMMANDs and
SENSORS of a closed-loop run of the reference (``ClosedLoop(through_wire=True)``
on the shipped arm) and must answer each cycle with that run's motor torque,
within ``tolerance_nm`` (0: bit for bit, as a fixed-point kernel answers).
"""
from __future__ import annotations

import math
import queue
import time
from dataclasses import dataclass, replace
from typing import Callable

import can

from robot_bus import protocol as p
from robot_bus.frames import FRAMES, cob_ids_sent_by, node_name
from robot_bus.transport import BusConfig, open_bus
from robot_emu.config import default_scenario
from robot_emu.errors import ConfigError
from robot_emu.wiring import Built, RunConfig

ANSWER_TIMEOUT_S = 2.0        # an SDO answer, a cycle's answers (lockstep: no hurry)
QUIET_S = 0.05                # how long "no answer" is listened for
SCENARIO_CYCLES = 300
O = p.JOINT_OBJECT_BY_NAME
CONTROLLER = 0           # Bench(axis=CONTROLLER): the robot controller is under test


@dataclass
class Check:
    name: str
    passed: bool
    detail: str = ""

    def line(self) -> str:
        return f"{'pass' if self.passed else 'FAIL'}: {self.name}" + (
            f" ({self.detail})" if self.detail else "")


class _Failed(Exception):
    """A check that cannot go on: the rest of the suite is not run."""


class Bench:
    """The robot controller's and the plant's side of the bus, toward joint ``axis``."""

    def __init__(self, bus: BusConfig, axis: int):
        self.axis = axis
        self.bus_config = bus
        self.robot = open_bus(bus.robot, fd=bus.fd)
        try:
            self.plant = (self.robot if bus.plant.same_bus(bus.robot)
                          else open_bus(bus.plant, fd=bus.fd))
        except BaseException:
            self.robot.shutdown()
            raise
        self.inbox: queue.Queue = queue.Queue()
        # only the frames of the node under test (our own loop back on udp_multicast)
        node = p.CONTROLLER_NODE_ID if axis == CONTROLLER else axis
        listener = _Collect(self.inbox, cob_ids_sent_by(node, p.JOINT_NODE_IDS))
        self.notifier = can.Notifier([b for b in {id(self.robot): self.robot,
                                                  id(self.plant): self.plant}.values()],
                                     [listener], timeout=0.01)

    def close(self) -> None:
        self.notifier.stop()
        for b in {id(self.robot): self.robot, id(self.plant): self.plant}.values():
            b.shutdown()

    # --- frames -----------------------------------------------------------------------
    def send(self, role: str, cob: int, data: bytes) -> None:
        fd = FRAMES[cob][0].fd or len(data) > 8       # as the table says (a longer one: FD)
        msg = can.Message(arbitration_id=cob, data=data, is_extended_id=False, is_fd=fd,
                          bitrate_switch=fd)
        (self.robot if role == "robot" else self.plant).send(msg)

    def expect(self, want: Callable[[can.Message], bool], timeout_s: float = ANSWER_TIMEOUT_S,
               keep: list | None = None) -> can.Message | None:
        """The first frame of the joint's for which ``want`` holds, within ``timeout_s``;
        others go to ``keep``."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            try:
                msg = self.inbox.get(timeout=left)
            except queue.Empty:
                return None
            if want(msg):
                return msg
            if keep is not None:
                keep.append(msg)

    def drain(self, seconds: float) -> list[can.Message]:
        out = []
        self.expect(lambda _m: False, seconds, out)
        return out

    def sdo(self, request: bytes) -> p.SdoFrame | None:
        self.send("robot", p.SDO_REQUEST_BASE + self.axis, request)
        msg = self.expect(lambda m: m.arbitration_id == p.SDO_RESPONSE_BASE + self.axis)
        return None if msg is None else p.decode_sdo(bytes(msg.data))

    def read(self, obj: p.SdoObject):
        answer = self.sdo(p.encode_sdo_upload_request(obj))
        if answer is None:
            raise _Failed(f"no SDO answer to a read of {obj.name} within {ANSWER_TIMEOUT_S:g} s")
        return answer

    def heartbeat(self, timeout_s: float) -> p.NmtState | None:
        msg = self.expect(lambda m: m.arbitration_id == p.HEARTBEAT_BASE + self.axis, timeout_s)
        return None if msg is None else p.decode_heartbeat(bytes(msg.data))

    def emcy(self, timeout_s: float) -> p.Emergency | None:
        msg = self.expect(lambda m: m.arbitration_id == p.EMCY_BASE + self.axis, timeout_s)
        return None if msg is None else p.decode_emcy(bytes(msg.data))

    def cycle_answers(self, k: int, timeout_s: float = ANSWER_TIMEOUT_S):
        """(MOTOR_TORQUE, STATUS) the joint sent for cycle k, and the other frames seen."""
        torque = status = None
        others: list = []
        deadline = time.monotonic() + timeout_s
        while torque is None or status is None:
            msg = self.expect(lambda m: m.arbitration_id in (p.MOTOR_TORQUE_BASE + self.axis,
                                                             p.STATUS_BASE + self.axis),
                              max(0.0, deadline - time.monotonic()), others)
            if msg is None:
                break
            data = bytes(msg.data)
            if msg.arbitration_id == p.STATUS_BASE + self.axis:
                frame = p.decode_status(data)
                if frame.cycle16 == k & 0xFFFF and status is None:
                    status = frame
                    continue
            else:
                frame = p.decode_motor_torque(data)
                if frame.cycle16 == k & 0xFFFF and torque is None:
                    torque = frame
                    continue
            others.append(msg)
        return torque, status, others


class _Collect(can.Listener):
    def __init__(self, inbox: queue.Queue, own: set):
        self.inbox = inbox
        self.own = own

    def on_message_received(self, msg: can.Message) -> None:
        if not msg.is_error_frame and msg.arbitration_id in self.own:
            self.inbox.put(msg)


# --- the reference ----------------------------------------------------------------------

def reference_run(config: RunConfig):
    """COMMAND and SENSORS inputs of every cycle and the reference kernel's motor torques,
    from a closed-loop run of the shipped arm over the codec."""
    built = Built(config)
    return built, built.reference_loop(variant="fixed").run(config.scenario.duration_s)


def bench_config(bus: BusConfig) -> RunConfig:
    """The default move, cut to SCENARIO_CYCLES, the joints in lockstep on ``bus``."""
    s = default_scenario(p.N_AXES)
    scenario = replace(s, duration_s=SCENARIO_CYCLES * p.CYCLE_PERIOD_S,
                       moves=[replace(s.moves[0], start_s=0.02, duration_s=1.5)])
    return RunConfig(scenario=scenario, bus=bus, pacing="lockstep", timeout_s=1.0)


# --- the suite --------------------------------------------------------------------------

def run_joint_suite(bus: BusConfig, axis: int, *, tolerance_nm: float = 0.0,
                    startup_timeout_s: float = 30.0,
                    on_check: Callable[[Check], None] | None = None) -> list[Check]:
    """Every check of the joint suite against joint ``axis`` on ``bus``, in order."""
    if axis not in p.JOINT_NODE_IDS:
        raise ConfigError(f"joint-{axis}: expected a joint 1..{p.N_AXES}")
    config = bench_config(bus)
    built, ref = reference_run(config)
    return _run_suite(Bench(bus, axis), on_check, lambda bench, check: _suite(
        bench, built, ref, axis, tolerance_nm, startup_timeout_s, check))


def _run_suite(bench: Bench, on_check, suite: Callable) -> list[Check]:
    """``suite(bench, check)`` with its checks collected in order; a suite that cannot go
    on, or a frame of the node under test that does not decode, is its last, failed check."""
    checks: list[Check] = []

    def check(name: str, passed: bool, detail: str = "") -> bool:
        c = Check(name, bool(passed), detail)
        checks.append(c)
        if on_check:
            on_check(c)
        return c.passed

    try:
        suite(bench, check)
    except _Failed as exc:
        check("the suite ran to its end", False, str(exc))
    except p.ProtocolError as exc:
        check("every frame of the node under test decodes", False, str(exc))
    finally:
        bench.close()
    return checks


def _suite(bench: Bench, built, ref, axis: int, tolerance_nm: float, startup_timeout_s: float,
           check) -> None:
    a = axis - 1
    if bench.heartbeat(startup_timeout_s) is None:
        check("heartbeat", False, f"none on 0x{p.HEARTBEAT_BASE + axis:03X} within "
                                  f"{startup_timeout_s:g} s")
        raise _Failed(f"joint-{axis} is not on the bus")
    # whatever it did before: back to its power-on parameters (CiA 301 reset node)
    bench.send("robot", p.NMT_ID, p.encode_nmt(p.NmtCommand.RESET_NODE, axis))
    state = bench.expect(lambda m: m.arbitration_id == p.HEARTBEAT_BASE + axis
                         and p.decode_heartbeat(bytes(m.data)) == p.NmtState.BOOT_UP)
    if not check("NMT RESET NODE: boot-up heartbeat", state is not None,
                 "" if state is not None else f"none within {ANSWER_TIMEOUT_S:g} s"):
        raise _Failed("the joint did not reset")

    # --- the object dictionary -----------------------------------------------------------
    answer = bench.read(O["heartbeat_period_ms"])
    period_ms = None if answer.is_abort else p.unpack_value(O["heartbeat_period_ms"], answer.data)
    check("SDO read of heartbeat_period_ms (0x1017)", bool(period_ms),
          f"{period_ms} ms" if period_ms else "refused")
    unknown = bench.sdo(bytes([p.SDO_UPLOAD_REQUEST, 0xFF, 0x2F, 0, 0, 0, 0, 0]))
    _abort_check(check, "SDO read of an object that does not exist", unknown, p.SdoAbort.NO_OBJECT)
    gain = bench.read(O["kp_nm_per_rad"])
    _abort_check(check, "SDO read of a gain before any was written", gain, p.SdoAbort.NO_DATA)
    ro = bench.sdo(p.encode_sdo_download(O["cycles_run"], 5))
    _abort_check(check, "SDO write of a read-only object (cycles_run)", ro, p.SdoAbort.READ_ONLY)
    short = bench.sdo(bytes([p.SDO_DOWNLOAD[2], O["kp_nm_per_rad"].index & 0xFF,
                             O["kp_nm_per_rad"].index >> 8, O["kp_nm_per_rad"].subindex,
                             0, 0, 0, 0]))
    _abort_check(check, "SDO write of the wrong size (2 bytes to a float32)", short,
                 p.SdoAbort.LENGTH_MISMATCH)
    drive = built.model.drives[a]
    want = {"stiffness_nm_per_rad": drive.stiffness_nm_per_rad,
            "derivative_filter_s": built.config.derivative_filter_s,
            "period_us": round(built.config.period_s * 1e6),
            "friction_coulomb_nm": drive.coulomb_friction_nm,
            "friction_torque_dependent": drive.torque_dependent_friction,
            "friction_viscous_nms_per_rad": drive.viscous_friction_nms_per_rad}
    differ = []
    for name, value in want.items():
        got = bench.read(O[name])
        have = None if got.is_abort else p.unpack_value(O[name], got.data)
        expected = value if O[name].kind != "f" else p.float32(value)
        if have != expected:
            differ.append(f"{name} {have} (expected {expected})")
    check("SDO read of the law's parameters (0x2030, 0x2031) as the drive's", not differ,
          "; ".join(differ))
    refused = []
    for obj, value in built.setups()[a].sdo_writes():
        got = bench.sdo(p.encode_sdo_download(obj, value))
        if got is None or got.is_abort:
            refused.append(f"{obj.name}: {'no answer' if got is None else hex(got.abort_code)}")
    if not check("SDO writes of limits, mode and gains, then commit_gains", not refused,
                 "; ".join(refused)):
        raise _Failed("the joint took no gains")

    # --- NMT ------------------------------------------------------------------------------
    period_s = (period_ms or 100) / 1e3
    state = bench.heartbeat(3 * period_s)
    check("heartbeat while PRE_OPERATIONAL", state == p.NmtState.PRE_OPERATIONAL,
          f"{getattr(state, 'name', 'none')} within {3 * period_s:g} s")
    bench.send("robot", p.NMT_ID, p.encode_nmt(p.NmtCommand.START, axis))
    seen = [bench.heartbeat(3 * period_s) for _ in range(2)]
    check("NMT START: heartbeat OPERATIONAL", p.NmtState.OPERATIONAL in seen,
          f"heard {[getattr(s, 'name', None) for s in seen]}")

    # --- the cycles, against the reference -----------------------------------------------
    n = ref.n_cycles
    last_normal = n - 12
    missing, wrong, errors = [], [], []
    worst = 0.0
    extra = []
    for k in range(last_normal):
        _send_cycle(bench, ref, k, axis)
        torque, status, others = bench.cycle_answers(k)
        extra += [m for m in others
                  if m.arbitration_id in (p.STATUS_BASE + axis, p.MOTOR_TORQUE_BASE + axis)]
        if torque is None or status is None:
            missing.append(k)
            if len(missing) >= 3:
                break
            continue
        if status.state != p.JointState.OPERATIONAL:
            wrong.append(f"cycle {k}: STATUS state {status.state.name}")
        err = abs(torque.tau_m_nm - ref["tau_m_nm"][k, a])
        worst = max(worst, err)
        if err > tolerance_nm and len(errors) < 3:
            errors.append(f"cycle {k}: tau_m {torque.tau_m_nm:.6g} N m, reference "
                          f"{ref['tau_m_nm'][k, a]:.6g}")
    extra += [m for m in bench.drain(QUIET_S)
              if m.arbitration_id in (p.STATUS_BASE + axis, p.MOTOR_TORQUE_BASE + axis)]
    check("one STATUS and one MOTOR_TORQUE per cycle, with its cycle counter",
          not missing and not extra,
          (f"none for cycles {missing}" if missing else "") +
          (f"{len(extra)} extra frames" if extra else ""))
    if missing:
        raise _Failed("the joint stopped answering cycles")
    check("STATUS state OPERATIONAL while tracking", not wrong, "; ".join(wrong[:3]))
    check(f"motor torque as the reference kernel's, within {tolerance_nm:g} N m", not errors,
          f"largest difference {worst:.3g} N m" + (f": {'; '.join(errors)}" if errors else ""))

    # --- stale, duplicated, missing, malformed --------------------------------------------
    k = last_normal
    before = _counter(bench, "rejected_frames")
    bench.send("robot", p.COMMAND_ID, _command(ref, k - 3))
    answered = [m for m in bench.drain(QUIET_S) if m.arbitration_id == p.STATUS_BASE + axis]
    after = _counter(bench, "rejected_frames")
    check("a stale COMMAND (3 cycles old) is refused and counted (rejected_frames)",
          not answered and after == before + 1,
          f"rejected_frames {before} -> {after}" + (", answered it" if answered else ""))
    _send_cycle(bench, ref, k, axis)
    torque, status, _ = bench.cycle_answers(k)
    check("the cycle after a stale COMMAND runs as usual", torque is not None and status is not None)
    bench.send("plant", p.SENSORS_BASE + axis, _sensors(ref, k, axis))
    again = [m for m in bench.drain(QUIET_S) if m.arbitration_id in
             (p.STATUS_BASE + axis, p.MOTOR_TORQUE_BASE + axis)]
    check("a repeated SENSORS is not answered again", not again, f"{len(again)} answers")

    k += 1
    bench.send("plant", p.SENSORS_BASE + axis, _sensors(ref, k, axis))    # no COMMAND(k)
    started = time.monotonic()
    torque, status, _ = bench.cycle_answers(k, 10.0)
    late_s = time.monotonic() - started
    check("SENSORS without COMMAND: the cycle runs late, on the held set-point",
          torque is not None and status is not None and status.state == p.JointState.OPERATIONAL,
          f"answered after {late_s:.2f} s" if torque is not None else "no answer within 10 s")

    k += 1
    bench.send("robot", p.COMMAND_ID, _command(ref, k)[:48])       # a valid FD length, not COMMAND's
    emcy = bench.emcy(1.0)
    check("a COMMAND of the wrong length: EMCY FRAME_LENGTH",
          emcy is not None and emcy.code == p.EmcyCode.FRAME_LENGTH,
          f"EMCY {emcy.code.name if emcy else 'none'}")
    _send_cycle(bench, ref, k, axis)
    torque, status, _ = bench.cycle_answers(k)
    check("the cycle after a malformed COMMAND runs as usual",
          torque is not None and status is not None)

    # --- silence, then NMT STOP -----------------------------------------------------------
    emcy = bench.emcy(10.0)
    check("the master falls silent: EMCY COMMUNICATION_TIMEOUT",
          emcy is not None and emcy.code == p.EmcyCode.COMMUNICATION_TIMEOUT,
          f"EMCY {emcy.code.name if emcy else 'none within 10 s'}")
    # the master is back (the joint holds) and the plant is not: COMMANDs keep coming,
    # SENSORS do not (after 0.2 s: one EMCY per code per 0.1 s, and the last was this code)
    bench.drain(0.2)
    braked = emcy = None
    deadline = time.monotonic() + 10.0
    k += 1
    while time.monotonic() < deadline and (braked is None or emcy is None):
        bench.send("robot", p.COMMAND_ID, p.encode_command(
            k, p.CommandMode.TRACK, p.ENABLE_MASK_ALL, ref["q2d_rad"][-1].tolist(),
            ref["gravity_nm"][-1].tolist(), ref["q2d_dot_rad_per_s"][-1].tolist()))
        k += 1
        for msg in bench.drain(0.05):
            if msg.arbitration_id == p.EMCY_BASE + axis and emcy is None:
                frame = p.decode_emcy(bytes(msg.data))
                if frame.code == p.EmcyCode.COMMUNICATION_TIMEOUT:
                    emcy = frame
            elif msg.arbitration_id == p.MOTOR_TORQUE_BASE + axis:
                if p.decode_motor_torque(bytes(msg.data)).brake:
                    braked = msg
    check("the plant falls silent while COMMANDs come: EMCY COMMUNICATION_TIMEOUT naming "
          "the plant, and the brake",
          emcy is not None and emcy.detail == p.PLANT_NODE_ID and braked is not None,
          f"EMCY {'detail 0x%02X' % emcy.detail if emcy else 'none'}, brake "
          f"{'seen' if braked else 'not seen'} within 10 s")
    bench.drain(QUIET_S)
    bench.send("robot", p.NMT_ID, p.encode_nmt(p.NmtCommand.STOP, axis))
    brake = state = None
    deadline = time.monotonic() + ANSWER_TIMEOUT_S
    # the last heartbeat counts: one the node sent before it took the STOP can still
    # arrive after it was sent (seen on a slow guest), and is no answer to it
    while (brake is None or state != p.NmtState.STOPPED) and time.monotonic() < deadline:
        msg = bench.expect(lambda m: m.arbitration_id in (p.MOTOR_TORQUE_BASE + axis,
                                                          p.HEARTBEAT_BASE + axis),
                           max(0.0, deadline - time.monotonic()))
        if msg is None:
            break
        if msg.arbitration_id == p.HEARTBEAT_BASE + axis:
            state = p.decode_heartbeat(bytes(msg.data))
        elif p.decode_motor_torque(bytes(msg.data)).brake:
            brake = msg
    check("NMT STOP: a braking MOTOR_TORQUE and heartbeat STOPPED",
          brake is not None and state == p.NmtState.STOPPED,
          f"brake {'seen' if brake else 'not seen'}, heartbeat {getattr(state, 'name', 'none')}")


def _abort_check(check, name: str, answer, code: p.SdoAbort) -> None:
    if answer is None:
        check(name, False, "no answer")
    elif not answer.is_abort:
        check(name, False, f"accepted; expected abort {code.name} 0x{int(code):08X}")
    else:
        got = answer.abort_code
        check(name, got == code, "" if got == code else
              f"abort 0x{got:08X}; expected {code.name} 0x{int(code):08X}")


def _counter(bench: Bench, name: str) -> int | None:
    answer = bench.read(O[name])
    return None if answer.is_abort else p.unpack_value(O[name], answer.data)


def _command(ref, k: int) -> bytes:
    return p.encode_command(k, p.CommandMode.TRACK, p.ENABLE_MASK_ALL,
                            ref["q2d_rad"][k].tolist(), ref["gravity_nm"][k].tolist(),
                            ref["q2d_dot_rad_per_s"][k].tolist())


def _sensors(ref, k: int, axis: int) -> bytes:
    a = axis - 1
    return p.encode_sensors(k, 0, float(ref["q1_meas_rad"][k, a]), float(ref["q2_meas_rad"][k, a]),
                            float(ref["tau_meas_nm"][k, a]))


def _send_cycle(bench: Bench, ref, k: int, axis: int) -> None:
    bench.send("robot", p.COMMAND_ID, _command(ref, k))
    bench.send("plant", p.SENSORS_BASE + axis, _sensors(ref, k, axis))


def checks_passed(checks: list[Check]) -> bool:
    return bool(checks) and all(c.passed for c in checks)


def node_under_test(name: str) -> int:
    """'joint-3' -> 3, 'robot-controller' -> CONTROLLER; ConfigError naming what is allowed."""
    names = {node_name(a): a for a in p.JOINT_NODE_IDS}
    names[node_name(p.CONTROLLER_NODE_ID)] = CONTROLLER
    if name not in names:
        raise ConfigError(f"{name!r}: expected the node under test: {', '.join(names)}")
    return names[name]



# --- the robot controller under test ------------------------------------------------------

CONTROLLER_NORMAL_CYCLES = 100
SILENT_AXIS = 4


def run_controller_suite(bus: BusConfig, *, startup_timeout_s: float = 30.0,
                         on_check: Callable[[Check], None] | None = None) -> list[Check]:
    """Every check of the robot-controller suite: the bench plays the plant and the seven
    joints (heartbeats, SDO answers, STATUS that tracks perfectly)."""
    config = bench_config(bus)
    built = Built(config)
    return _run_suite(Bench(bus, CONTROLLER), on_check, lambda bench, check: _controller_suite(
        bench, built, startup_timeout_s, check))


def _heartbeats(bench: Bench, state: p.NmtState, silent: int | None = None) -> None:
    for node in (*p.JOINT_NODE_IDS, p.PLANT_NODE_ID):
        if node != silent:
            bench.send("robot", p.HEARTBEAT_BASE + node, p.encode_heartbeat(state))


def _controller_suite(bench: Bench, built, startup_timeout_s: float, check) -> None:
    _heartbeats(bench, p.NmtState.BOOT_UP)
    # --- configuration over SDO, then NMT START ---------------------------------------
    written: dict[int, dict[str, object]] = {a: {} for a in p.JOINT_NODE_IDS}
    started = None
    deadline = time.monotonic() + startup_timeout_s
    next_heartbeat = time.monotonic() + 0.1
    while started is None and time.monotonic() < deadline:
        msg = bench.expect(lambda m: True, 0.05)
        if time.monotonic() >= next_heartbeat:
            _heartbeats(bench, p.NmtState.PRE_OPERATIONAL)
            next_heartbeat += 0.1
        if msg is None:
            continue
        cob, data = msg.arbitration_id, bytes(msg.data)
        if p.SDO_REQUEST_BASE < cob <= p.SDO_REQUEST_BASE + p.N_AXES:
            axis = cob - p.SDO_REQUEST_BASE
            sdo = p.decode_sdo(data)
            obj = p.JOINT_OBJECT_BY_KEY.get((sdo.index, sdo.subindex))
            if obj is not None and sdo.size is not None:
                written[axis][obj.name] = p.unpack_value(obj, sdo.data)
            bench.send("robot", p.SDO_RESPONSE_BASE + axis,
                       p.encode_sdo_download_response(sdo.index, sdo.subindex))
        elif cob == p.NMT_ID:
            command, node = p.decode_nmt(data)
            if command == p.NmtCommand.START:
                started = node
    if not check("NMT START after the boot-ups", started is not None,
                 "" if started is not None else f"none within {startup_timeout_s:g} s"):
        raise _Failed("the controller did not start the nodes")
    gains = ("kp_nm_per_rad", "kd_nms_per_rad", "kt_nm_per_rad", "ks_nms_per_rad")
    unconfigured = [f"joint-{a}" for a, w in written.items()
                    if not all(g in w and math.isfinite(w[g]) for g in gains)
                    or w.get("commit_gains") != 1]
    check("every joint's gains written and committed over SDO before NMT START",
          not unconfigured, f"not: {', '.join(unconfigured)}" if unconfigured else "")

    # --- the cycles -----------------------------------------------------------------------
    drives = built.model.drives
    step_max = [d.max_velocity_rad_per_s * built.config.period_s for d in drives]
    problems: list[str] = []
    last_q2d = None
    k_expected = 0
    seen: list = []                   # the controller's other frames (EMCY, NMT, SDO)
    next_beat = time.monotonic()

    def next_cycle(answer_axes) -> tuple[int, p.Command] | None:
        """SYNC(k) and COMMAND(k) of the controller; STATUS(k) of ``answer_axes`` back
        (and the heartbeats of those and the plant: a silent joint is silent)."""
        nonlocal next_beat
        if time.monotonic() >= next_beat:
            silent = next((a for a in p.JOINT_NODE_IDS if a not in answer_axes), None)
            _heartbeats(bench, p.NmtState.OPERATIONAL, silent)
            next_beat = time.monotonic() + 0.1
        sync = bench.expect(lambda m: m.arbitration_id == p.SYNC_ID, 10.0, seen)
        if sync is None:
            return None
        k = p.decode_sync(bytes(sync.data))
        msg = bench.expect(lambda m: m.arbitration_id == p.COMMAND_ID, ANSWER_TIMEOUT_S, seen)
        if msg is None:
            problems.append(f"cycle {k}: SYNC without COMMAND")
            return None
        command = p.decode_command(bytes(msg.data))
        if command.cycle16 != k & 0xFFFF:
            problems.append(f"cycle {k}: COMMAND stamped {command.cycle16}")
        for a in answer_axes:
            q2d, g = command.q2d_rad[a - 1], command.gravity_nm[a - 1]
            bench.send("robot", p.STATUS_BASE + a,
                       p.encode_status(k, p.JointState.OPERATIONAL, 0, q2d, g, g))
        return k, command

    for _ in range(CONTROLLER_NORMAL_CYCLES):
        got = next_cycle(p.JOINT_NODE_IDS)
        if got is None:
            break
        k, command = got
        if k != k_expected:
            problems.append(f"SYNC {k}, expected {k_expected}")
        k_expected = k + 1
        if command.mode != p.CommandMode.TRACK or command.enable_mask != p.ENABLE_MASK_ALL:
            problems.append(f"cycle {k}: mode {command.mode.name}, enable 0x{command.enable_mask:02x}")
        for a, d in enumerate(drives):
            lo, hi = d.position_limits_rad
            q = command.q2d_rad[a]
            if not lo <= q <= hi:
                problems.append(f"cycle {k}: axis {a + 1} set-point {q:.4f} rad outside its limits")
            if last_q2d is not None and abs(q - last_q2d[a]) > step_max[a] + 1e-9:
                problems.append(f"cycle {k}: axis {a + 1} set-point step "
                                f"{abs(q - last_q2d[a]) * 1e3:.3g} mrad, faster than the drive")
            if abs(command.q2d_dot_rad_per_s[a]) > d.max_velocity_rad_per_s:
                problems.append(f"cycle {k}: axis {a + 1} velocity feed-forward "
                                f"{command.q2d_dot_rad_per_s[a]:.3g} rad/s, faster than the drive")
        last_q2d = command.q2d_rad
    check(f"{CONTROLLER_NORMAL_CYCLES} cycles: SYNC k, k+1, ... each with its COMMAND(k), TRACK, "
          "every axis enabled, set-points within limits and peak velocity",
          k_expected == CONTROLLER_NORMAL_CYCLES and not problems,
          "; ".join(problems[:3]) or ("" if k_expected == CONTROLLER_NORMAL_CYCLES
                                      else f"stopped after {k_expected} cycles"))
    if k_expected < CONTROLLER_NORMAL_CYCLES:
        raise _Failed("the controller stopped cycling")

    # --- a joint falls silent ---------------------------------------------------------------
    others = [a for a in p.JOINT_NODE_IDS if a != SILENT_AXIS]
    emcys, hold_at, stop_at, k = [], None, None, None
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and stop_at is None:
        got = next_cycle(others)
        if got is not None:
            k, command = got
            if hold_at is None and command.mode == p.CommandMode.HOLD:
                hold_at = k
        while seen:
            m = seen.pop(0)
            if m.arbitration_id == p.EMCY_BASE + p.CONTROLLER_NODE_ID:
                emcys.append(p.decode_emcy(bytes(m.data)))
            elif m.arbitration_id == p.NMT_ID and \
                    p.decode_nmt(bytes(m.data))[0] == p.NmtCommand.STOP:
                stop_at = k
        if got is None:
            break
    if stop_at is None:
        msg = bench.expect(lambda m: m.arbitration_id == p.NMT_ID
                           and p.decode_nmt(bytes(m.data))[0] == p.NmtCommand.STOP, 5.0)
        stop_at = k if msg is not None else None
    check(f"joint-{SILENT_AXIS} falls silent: COMMAND mode HOLD to every joint",
          hold_at is not None, f"from cycle {hold_at}" if hold_at is not None else "never")
    blamed = [e for e in emcys if e.code == p.EmcyCode.COMMUNICATION_TIMEOUT]
    check(f"... an EMCY COMMUNICATION_TIMEOUT of the controller naming joint-{SILENT_AXIS}",
          any(e.detail == SILENT_AXIS for e in blamed),
          ", ".join(f"{e.code.name} detail {e.detail}" for e in emcys) or "no EMCY")
    check("... then NMT STOP", stop_at is not None,
          f"at cycle {stop_at}" if stop_at is not None else "no NMT STOP")
