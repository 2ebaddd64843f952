"""The joint DSP node: one axis, the C law (eq. 6) between the bus and the plant.

Per cycle k (DESIGN.md section 3): on SENSORS(k) from the plant and COMMAND(k)
from the robot controller, whichever comes last, run the law once and send
MOTOR_TORQUE(k) (plant bus) then STATUS(k) (robot bus).  Lockstep waits for
both; real time waits at most ``command_grace_s`` after SENSORS(k) and then
uses the last valid set-point (counted as late).

Safe states (docs/protocol.md "Safe states and faults"):

- HOLD: the law keeps running on fresh sensors with the set-point frozen at
  the last valid COMMAND (and its gravity feed-forward).  Entered on
  COMMAND mode HOLD, a COMMAND timeout, or a set-point outside the limits.
- BRAKED: no torque, MOTOR_TORQUE carries the brake request.  Entered when the
  sensors fall silent, on repeated invalid sensor input, before gains are
  committed, or with the axis disabled in COMMAND.

Gains arrive through the SDO object dictionary (``protocol.JOINT_OBJECTS``):
staged in 0x2000, applied only by a commit (0x2001) that passes
``joint_dsp.gains.validate_gains`` for this axis's plant.  The node never
imports the plant or the robot controller.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from joint_dsp.errors import JointDspError
from joint_dsp.gains import JointGains, JointPlantLinear, validate_gains
from joint_dsp.kernel import (FLAG_INVALID_INPUT, FrictionCompensation, JointLaw, LawConfig)
from robot_bus import protocol as p
from robot_bus.node import Node

INVALID_INPUT_CYCLES_TO_BRAKE = 3

_S = p.JointState
# The joint's state machine: the only transitions it may take (docs/protocol.md).
# HOLD is latched: only NMT (pre-operational, stop) or a brake leaves it.
# STOPPED is final until NMT START, which leads to PRE_OPERATIONAL (braked) first.
JOINT_STATE_EDGES: dict[p.JointState, frozenset[p.JointState]] = {
    _S.BOOT: frozenset({_S.PRE_OPERATIONAL}),
    _S.PRE_OPERATIONAL: frozenset({_S.OPERATIONAL, _S.HOLD, _S.BRAKED, _S.STOPPED}),
    _S.OPERATIONAL: frozenset({_S.PRE_OPERATIONAL, _S.HOLD, _S.BRAKED, _S.STOPPED}),
    _S.HOLD: frozenset({_S.PRE_OPERATIONAL, _S.BRAKED, _S.STOPPED}),
    _S.BRAKED: frozenset({_S.PRE_OPERATIONAL, _S.STOPPED}),
    _S.STOPPED: frozenset({_S.PRE_OPERATIONAL}),
}


@dataclass(frozen=True)
class JointNodeConfig:
    """What one joint DSP knows: its drive, its limits, its pacing (SI units)."""

    axis: int                              # 1..7
    stiffness_nm_per_rad: float
    motor_torque_rating_nm: float          # the drive's limit; SDO may only lower it
    position_limits_rad: tuple[float, float]
    plant_linear: JointPlantLinear | None = None   # for gain validation; None: kernel checks only
    variant: str = "fixed"
    period_s: float = 1e-3
    derivative_filter_s: float = 5e-4
    friction_compensation: FrictionCompensation = field(default_factory=FrictionCompensation)
    strict_passivity: bool = False
    pacing: str = "lockstep"
    timeout_s: float = 0.25                # silence of COMMAND / SENSORS that is a fault
    command_grace_s: float = 4e-4          # real time: wait this long for COMMAND(k)
    heartbeat_period_s: float = 0.1
    exit_on_stop: bool = True

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["plant_linear"] = None if self.plant_linear is None else vars(self.plant_linear).copy()
        d["friction_compensation"] = vars(self.friction_compensation).copy()
        d["position_limits_rad"] = list(self.position_limits_rad)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "JointNodeConfig":
        d = dict(d)
        if d.get("plant_linear") is not None:
            d["plant_linear"] = JointPlantLinear(**d["plant_linear"])
        d["friction_compensation"] = FrictionCompensation(**d.get("friction_compensation", {}))
        d["position_limits_rad"] = tuple(d["position_limits_rad"])
        return cls(**d)


class JointDspNode(Node):
    def __init__(self, config: JointNodeConfig, record: bool = False):
        super().__init__(heartbeat_period_s=config.heartbeat_period_s)
        if not 1 <= config.axis <= p.N_AXES:
            raise JointDspError(f"axis {config.axis} is not 1..{p.N_AXES}")
        self.config = config
        self.axis = config.axis
        self.node_id = config.axis
        self.name = f"joint-{config.axis}"
        self.state = p.JointState.PRE_OPERATIONAL
        self._staged = {"kp_nm_per_rad": math.nan, "kd_nms_per_rad": math.nan,
                        "kt_nm_per_rad": math.nan, "ks_nms_per_rad": math.nan}
        self.gains: JointGains | None = None
        self.control_mode = p.CONTROL_MODE_STATE_FEEDBACK
        self.torque_limit_nm = config.motor_torque_rating_nm
        self.position_min_rad, self.position_max_rad = config.position_limits_rad
        self.law: JointLaw | None = None
        self._pending_config: LawConfig | None = None
        self._started = False                  # NMT START seen
        self._commands: dict[int, p.Command] = {}   # cycle16 -> command not yet used
        self._sensors: p.SensorsFrame | None = None  # waiting for its COMMAND
        self._sensors_at_ns = 0
        self._last_sensor_cycle: int | None = None   # cycle16 of the last SENSORS used
        self._held: tuple[float, float] | None = None   # (q2d, g) of the last valid command
        self._last_command_ns: int | None = None
        self._last_sensors_ns: int | None = None
        self._invalid_inputs = 0
        self._cycle_full = 0
        self.record = record
        self.trace: dict[str, list] = {k: [] for k in (
            "cycle", "q2d_rad", "gravity_nm", "q1_meas_rad", "q2_meas_rad", "tau_meas_nm",
            "tau_m_nm", "q1d_rad", "q1_dot_est_rad_per_s", "tau_dot_est_nm_per_s", "flags",
            "state")}

    # --- bus wiring ------------------------------------------------------------------
    def subscriptions(self):
        return {"robot": [p.NMT_ID, p.COMMAND_ID, p.SDO_REQUEST_BASE + self.node_id],
                "plant": [p.SENSORS_BASE + self.axis]}

    def next_deadline_ns(self):
        deadlines = [super().next_deadline_ns()]
        if self._sensors is not None:
            wait = (self.config.command_grace_s if self.config.pacing == "realtime"
                    else self.config.timeout_s)
            deadlines.append(self._sensors_at_ns + int(wait * 1e9))
        timeout_ns = int(self.config.timeout_s * 1e9)
        if self.state in (p.JointState.OPERATIONAL, p.JointState.HOLD):
            if self._last_command_ns is not None and self.state == p.JointState.OPERATIONAL:
                deadlines.append(self._last_command_ns + self._command_timeout_ns())
            if self._last_sensors_ns is not None:
                deadlines.append(self._last_sensors_ns + self._command_timeout_ns())
        deadlines = [d for d in deadlines if d is not None]
        return min(deadlines) if deadlines else None

    def _command_timeout_ns(self) -> int:
        # lockstep: a stalled cycle silences everybody; the master diagnoses first
        # (after timeout_s), the joints only when the master itself is gone
        factor = 2 if self.config.pacing == "lockstep" else 1
        return int(factor * self.config.timeout_s * 1e9)

    def on_timer(self, now_ns: int) -> None:
        super().on_timer(now_ns)
        timeout_ns = int(self.config.timeout_s * 1e9)
        if self._sensors is not None:
            wait = (self.config.command_grace_s if self.config.pacing == "realtime"
                    else self.config.timeout_s)
            if now_ns >= self._sensors_at_ns + int(wait * 1e9):
                # COMMAND(k) did not come in time: run on the last valid set-point
                self.counters.late_frames += 1
                sensors, self._sensors = self._sensors, None
                self._run(sensors, None, now_ns, on_time=False)
        if self.state in (p.JointState.OPERATIONAL, p.JointState.HOLD):
            if (self._last_sensors_ns is not None
                    and now_ns - self._last_sensors_ns > self._command_timeout_ns()):
                self._enter(p.JointState.BRAKED, p.EmcyCode.COMMUNICATION_TIMEOUT,
                            p.PLANT_NODE_ID, now_ns)
                self.failure = "sensors (plant) fell silent"
                self.send_brake(now_ns)
            elif (self.state == p.JointState.OPERATIONAL and self._last_command_ns is not None
                  and now_ns - self._last_command_ns > self._command_timeout_ns()):
                self._enter(p.JointState.HOLD, p.EmcyCode.COMMUNICATION_TIMEOUT,
                            p.CONTROLLER_NODE_ID, now_ns)
                self.failure = "COMMAND (robot controller) fell silent"

    def stop(self, reason: str) -> None:
        self.state = p.JointState.STOPPED
        self.send_brake(0)
        self.done = True

    def send_brake(self, now_ns: int) -> None:
        self.send("plant", p.MOTOR_TORQUE_BASE + self.axis,
                  p.encode_motor_torque(self._cycle_full, 0, p.MotorControl.BRAKE, 0.0), fd=True)

    def _enter(self, state: p.JointState, code: p.EmcyCode, detail: int, now_ns: int) -> None:
        if state != self.state:
            self.state = state
            self.emcy(code, state, self._cycle_full, detail, now_ns)

    # --- frames ----------------------------------------------------------------------
    def on_frame(self, role: str, arbitration_id: int, data: bytes, now_ns: int) -> None:
        if role == "plant" and arbitration_id == p.SENSORS_BASE + self.axis:
            self._on_sensors(data, now_ns)
        elif arbitration_id == p.COMMAND_ID:
            self._on_command(data, now_ns)
        elif arbitration_id == p.SDO_REQUEST_BASE + self.node_id:
            self._on_sdo(data, now_ns)
        elif arbitration_id == p.NMT_ID:
            self._on_nmt(data, now_ns)
        else:
            self.counters.reject("unexpected COB-ID")

    def _on_command(self, data: bytes, now_ns: int) -> None:
        if self._pending_config is not None:    # committed gains take effect from here
            self.law.set_config(self._pending_config)
            self._pending_config = None
        try:
            command = p.decode_command(data)
        except p.FrameLengthError:
            self.counters.reject("COMMAND length")
            self.emcy(p.EmcyCode.FRAME_LENGTH, self.state, self._cycle_full, p.COMMAND_ID, now_ns)
            return
        except p.FrameValueError:
            self.counters.reject("COMMAND value")
            self.emcy(p.EmcyCode.FRAME_RANGE, self.state, self._cycle_full, self.axis, now_ns)
            return
        a = self.axis - 1
        q2d = command.q2d_rad[a]
        if command.enabled(self.axis) and not self.position_min_rad <= q2d <= self.position_max_rad:
            self.counters.reject("set-point out of range")
            self.emcy(p.EmcyCode.SETPOINT_OUT_OF_RANGE, self.state, self._cycle_full, self.axis,
                      now_ns)
            return
        if self._last_sensor_cycle is not None and \
                p.cycle_delta(command.cycle16, self._cycle_full) <= 0 and self._sensors is None:
            # for a cycle whose law already ran (or older): stale or duplicate
            self.counters.reject("COMMAND stale")
            return
        if command.cycle16 in self._commands:
            self.counters.reject("COMMAND duplicate")
            return
        self._commands[command.cycle16] = command
        self._last_command_ns = now_ns
        if len(self._commands) > 4:   # keep only the newest few (no unbounded growth)
            for key in sorted(self._commands, key=lambda c: p.cycle_delta(c, command.cycle16))[:-4]:
                del self._commands[key]
        if self._sensors is not None and self._sensors.cycle16 == command.cycle16:
            sensors, self._sensors = self._sensors, None
            self._run(sensors, self._commands.pop(command.cycle16), now_ns, on_time=True)

    def _on_sensors(self, data: bytes, now_ns: int) -> None:
        try:
            sensors = p.decode_sensors(data)
        except p.ProtocolError as exc:
            self.reject_malformed("SENSORS", exc)
            return
        if self._last_sensor_cycle is not None:
            d = p.cycle_delta(sensors.cycle16, self._cycle_full)
            if d <= 0:
                self.counters.reject("SENSORS stale")
                self.emcy(p.EmcyCode.FRAME_STALE, self.state, self._cycle_full,
                          p.SENSORS_BASE + self.axis, now_ns)
                return
            if self._sensors is not None:   # the previous cycle never got its COMMAND:
                self.counters.late_frames += 1   # run it now, still as that cycle
                old, self._sensors = self._sensors, None
                self._run(old, None, now_ns, on_time=False)
            if d > 1:
                self.counters.missed_cycles += d - 1
            self._cycle_full += d
        else:
            self._cycle_full = sensors.cycle16
        self._last_sensor_cycle = sensors.cycle16
        self._last_sensors_ns = now_ns
        command = self._commands.pop(sensors.cycle16, None)
        if command is not None:
            self._run(sensors, command, now_ns, on_time=True)
        elif self.law is not None and self.state != p.JointState.STOPPED:
            # configured: the law runs when COMMAND(k) is in (it may come after SENSORS(k),
            # and NMT START travels before COMMAND on the robot bus, never after)
            self._sensors = sensors
            self._sensors_at_ns = now_ns
        else:
            self._run(sensors, None, now_ns, on_time=True)

    # --- the cycle -------------------------------------------------------------------
    def _run(self, sensors: p.SensorsFrame, command: p.Command | None, now_ns: int,
             on_time: bool) -> None:
        a = self.axis - 1
        cycle = self._cycle_full
        # drop commands older than this cycle
        for key in [c for c in self._commands if p.cycle_delta(c, cycle) <= 0]:
            del self._commands[key]
        if command is not None and self._started and self.state != p.JointState.BRAKED \
                and self.law is not None:
            if not command.enabled(self.axis):
                self.state = p.JointState.PRE_OPERATIONAL
            elif command.mode == p.CommandMode.TRACK and self.state != p.JointState.HOLD:
                self.state = p.JointState.OPERATIONAL
                self._held = (command.q2d_rad[a], command.gravity_nm[a])
            elif command.mode == p.CommandMode.HOLD:
                if self._held is None:
                    self._held = (command.q2d_rad[a], command.gravity_nm[a])
                self.state = p.JointState.HOLD
        setpoint = self._held
        running = (self.state in (p.JointState.OPERATIONAL, p.JointState.HOLD)
                   and setpoint is not None and self.law is not None)
        self.counters.cycles += 1
        self.window.record(on_time and running)
        if not running:
            self.send("plant", p.MOTOR_TORQUE_BASE + self.axis,
                      p.encode_motor_torque(cycle, 0, p.MotorControl.BRAKE, 0.0), fd=True)
            self.send("robot", p.STATUS_BASE + self.axis,
                      p.encode_status(cycle, self.state, 0, sensors.q2_rad, sensors.tau_nm, 0.0),
                      fd=True)
            self._record(cycle, math.nan, math.nan, sensors, None)
            return
        q2d, g = setpoint
        out = self.law.step(sensors.q1_rad, sensors.q2_rad, sensors.tau_nm, q2d, g)
        if out.flags & FLAG_INVALID_INPUT:
            self._invalid_inputs += 1
            if self._invalid_inputs >= INVALID_INPUT_CYCLES_TO_BRAKE:
                self._enter(p.JointState.BRAKED, p.EmcyCode.INVALID_SENSOR_INPUT, self.axis, now_ns)
                self.failure = "invalid sensor input"
        else:
            self._invalid_inputs = 0
        control = p.MotorControl.BRAKE if self.state == p.JointState.BRAKED else 0
        self.send("plant", p.MOTOR_TORQUE_BASE + self.axis,
                  p.encode_motor_torque(cycle, out.flags, control, out.tau_m_nm), fd=True)
        self.send("robot", p.STATUS_BASE + self.axis,
                  p.encode_status(cycle, self.state, out.flags, sensors.q2_rad, sensors.tau_nm,
                                  out.tau_m_nm), fd=True)
        self._record(cycle, q2d, g, sensors, out)

    def _record(self, cycle, q2d, g, sensors, out) -> None:
        if not self.record:
            return
        t = self.trace
        t["cycle"].append(cycle)
        t["q2d_rad"].append(q2d)
        t["gravity_nm"].append(g)
        t["q1_meas_rad"].append(sensors.q1_rad)
        t["q2_meas_rad"].append(sensors.q2_rad)
        t["tau_meas_nm"].append(sensors.tau_nm)
        t["tau_m_nm"].append(out.tau_m_nm if out else 0.0)
        t["q1d_rad"].append(out.q1d_rad if out else math.nan)
        t["q1_dot_est_rad_per_s"].append(out.q1_dot_rad_per_s if out else math.nan)
        t["tau_dot_est_nm_per_s"].append(out.tau_dot_nm_per_s if out else math.nan)
        t["flags"].append(out.flags if out else 0)
        t["state"].append(int(self.state))

    # --- NMT and SDO -----------------------------------------------------------------
    def _on_nmt(self, data: bytes, now_ns: int) -> None:
        try:
            command, node = p.decode_nmt(data)
        except p.ProtocolError:
            self.counters.reject("NMT")
            return
        if node not in (0, self.node_id):
            return
        if command == p.NmtCommand.START:
            if self.law is None:
                self.emcy(p.EmcyCode.PARAMETER_REFUSED, self.state, self._cycle_full, 0xFFFF,
                          now_ns)
                return
            self._started = True
            self.nmt_state = p.NmtState.OPERATIONAL
        elif command == p.NmtCommand.STOP:
            self.state = p.JointState.STOPPED
            self.nmt_state = p.NmtState.STOPPED
            self._started = False
            self.send_brake(now_ns)
            self.send("robot", p.HEARTBEAT_BASE + self.node_id,
                      p.encode_heartbeat(p.NmtState.STOPPED))
            if self.config.exit_on_stop:
                self.done = True
        elif command == p.NmtCommand.PRE_OPERATIONAL:
            self._started = False
            self.state = p.JointState.PRE_OPERATIONAL
            self.nmt_state = p.NmtState.PRE_OPERATIONAL

    def _sdo_reply(self, data: bytes) -> None:
        self.send("robot", p.SDO_RESPONSE_BASE + self.node_id, data)

    def _on_sdo(self, data: bytes, now_ns: int) -> None:
        try:
            req = p.decode_sdo(data)
        except p.FrameLengthError:
            self.counters.reject("SDO length")
            return
        except p.FrameValueError:
            self._sdo_reply(p.encode_sdo_abort(int.from_bytes(data[1:3], "little"), data[3],
                                               p.SdoAbort.COMMAND_INVALID))
            return
        obj = p.JOINT_OBJECT_BY_KEY.get((req.index, req.subindex))
        if obj is None:
            known_index = any(o.index == req.index for o in p.JOINT_OBJECTS)
            self._sdo_reply(p.encode_sdo_abort(req.index, req.subindex,
                                               p.SdoAbort.NO_SUBINDEX if known_index
                                               else p.SdoAbort.NO_OBJECT))
            return
        if req.command == p.SDO_UPLOAD_REQUEST:
            if obj.access == "wo":
                self._sdo_reply(p.encode_sdo_abort(obj.index, obj.subindex, p.SdoAbort.WRITE_ONLY))
                return
            self._sdo_reply(p.encode_sdo_upload_response(obj, self._read(obj.name)))
            return
        if req.size is None or req.command not in (0x23, 0x2B, 0x2F):
            self._sdo_reply(p.encode_sdo_abort(obj.index, obj.subindex, p.SdoAbort.COMMAND_INVALID))
            return
        if obj.access == "ro":
            self._sdo_reply(p.encode_sdo_abort(obj.index, obj.subindex, p.SdoAbort.READ_ONLY))
            return
        if req.size != obj.size:
            self._sdo_reply(p.encode_sdo_abort(obj.index, obj.subindex, p.SdoAbort.LENGTH_MISMATCH))
            return
        abort = self._write(obj.name, p.unpack_value(obj, req.data), now_ns)
        if abort is None:
            self._sdo_reply(p.encode_sdo_download_response(obj.index, obj.subindex))
        else:
            self._sdo_reply(p.encode_sdo_abort(obj.index, obj.subindex, abort))

    def _read(self, name: str):
        c = self.counters
        values = {
            "heartbeat_period_ms": self.heartbeat_period_ns // 1_000_000,
            "control_mode": self.control_mode,
            "motor_torque_limit_nm": self.torque_limit_nm,
            "position_min_rad": self.position_min_rad,
            "position_max_rad": self.position_max_rad,
            "cycles_run": c.cycles, "late_frames": c.late_frames,
            "missed_cycles": c.missed_cycles, "rejected_frames": c.rejected_frames,
            "success_rate_percent": round(self.window.success_rate * 100),
        }
        if name in self._staged:
            # the active gains once committed, else what is staged so far
            return getattr(self.gains, name) if self.gains is not None else self._staged[name]
        return values[name]

    def _write(self, name: str, value, now_ns: int) -> int | None:
        """Apply one SDO write; None or an abort code."""
        if name in self._staged:
            if not math.isfinite(value):
                return p.SdoAbort.VALUE_RANGE
            self._staged[name] = float(value)
            return None
        if name == "commit_gains":
            if value != 1:
                return p.SdoAbort.VALUE_RANGE
            return self._commit(now_ns)
        if name == "control_mode":
            if value not in (p.CONTROL_MODE_STATE_FEEDBACK, p.CONTROL_MODE_PD):
                return p.SdoAbort.VALUE_RANGE
            self.control_mode = int(value)
            return None
        if name == "heartbeat_period_ms":
            self.heartbeat_period_ns = int(value) * 1_000_000
            return None
        if name == "motor_torque_limit_nm":
            if not 0 < value <= self.config.motor_torque_rating_nm:
                return (p.SdoAbort.VALUE_TOO_HIGH if value > self.config.motor_torque_rating_nm
                        else p.SdoAbort.VALUE_TOO_LOW)
            self.torque_limit_nm = float(value)
            return self._apply_law() if self.gains is not None else None
        if name in ("position_min_rad", "position_max_rad"):
            lo, hi = self.config.position_limits_rad
            if not lo - 1e-6 <= value <= hi + 1e-6:
                return p.SdoAbort.VALUE_RANGE
            if name == "position_min_rad":
                self.position_min_rad = float(value)
            else:
                self.position_max_rad = float(value)
            return None
        return p.SdoAbort.NO_OBJECT

    def _commit(self, now_ns: int) -> int | None:
        staged = dict(self._staged)
        if any(math.isnan(v) for v in staged.values()):
            return p.SdoAbort.DEVICE_STATE   # not all four gains written
        if self.control_mode == p.CONTROL_MODE_PD:
            staged["kt_nm_per_rad"] = 0.0
            staged["ks_nms_per_rad"] = 0.0
        gains = JointGains(**staged)
        if self.config.plant_linear is not None:
            try:
                validate_gains(self.config.plant_linear, gains,
                               strict_passivity=self.config.strict_passivity,
                               period_s=self.config.period_s,
                               derivative_filter_s=self.config.derivative_filter_s)
            except JointDspError as exc:
                condition = getattr(exc, "condition", "")
                detail = {"(24)": 24, "(27)": 27, "(36)": 36}.get(condition, 1)
                self.emcy(p.EmcyCode.PARAMETER_REFUSED, self.state, self._cycle_full, detail,
                          now_ns)
                self.failure = f"gains refused: {exc}"
                return p.SdoAbort.VALUE_RANGE
        previous = self.gains
        self.gains = gains
        abort = self._apply_law()
        if abort is not None:
            self.gains = previous
        return abort

    def _apply_law(self) -> int | None:
        """Check the new law configuration now; a running joint switches to it with the
        next COMMAND (robot-bus order), so the switch cycle does not depend on timing."""
        cfg = self._law_config()
        try:
            if self.law is None:
                self.law = JointLaw(cfg, self.config.variant)
            else:
                JointLaw(cfg, self.config.variant)      # validates; raises on refusal
                self._pending_config = cfg
        except JointDspError as exc:
            self.failure = f"gains refused by the kernel: {exc}"
            return p.SdoAbort.VALUE_RANGE
        return None

    def _law_config(self) -> LawConfig:
        return LawConfig(gains=self.gains, stiffness_nm_per_rad=self.config.stiffness_nm_per_rad,
                        motor_torque_limit_nm=self.torque_limit_nm,
                        friction_compensation=self.config.friction_compensation,
                        derivative_filter_s=self.config.derivative_filter_s,
                        period_s=self.config.period_s)

    def report(self) -> dict:
        r = super().report()
        r.update(axis=self.axis, state=self.state.name,
                 gains=None if self.gains is None else vars(self.gains).copy())
        return r
