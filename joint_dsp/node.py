"""The joint DSP node: one axis, the C law (eq. 6) between the bus and the plant.

Per cycle k: on SENSORS(k) from the plant and COMMAND(k)
from the robot controller, whichever comes last, run the law once and send
MOTOR_TORQUE(k) (plant bus) then STATUS(k) (robot bus).  Lockstep waits for
both; real time waits at most ``command_grace_s`` after SENSORS(k) and then
uses the last valid set-point (counted as late).

Safe states (docs/protocol.md "Safe states and faults"):

- HOLD: the law keeps running on fresh sensors with the set-point frozen at
  the last valid COMMAND (and its gravity feed-forward).  Entered on
  COMMAND mode HOLD or when the robot controller falls silent.
- BRAKED: no torque, MOTOR_TORQUE carries the brake request.  Entered when the
  sensors fall silent while the controller is alive, or on repeated invalid
  or implausible sensor input.  PRE_OPERATIONAL (before gains, axis disabled)
  and STOPPED (NMT STOP, Ctrl-C) brake too; STOPPED stays until NMT START.

Nothing from the bus is taken on trust: a COMMAND for a cycle far ahead, a
second, different COMMAND for one cycle, a set-point outside the limits or
further from the last one than the axis's peak velocity allows, a SENSORS
frame whose cycle leaps ahead of the clock, or a reading outside the joint's
range is counted, reported (rate-limited EMCY) and not used; the cycle runs
on the last valid set-point.

Gains arrive through the SDO object dictionary (``protocol.JOINT_OBJECTS``):
staged in 0x2000, applied only by a commit (0x2001) that passes
``joint_dsp.gains.validate_gains`` for this axis's plant, over the inertia interval
staged in 0x2002 (scheduled gains) or the axis's whole range.  The node never
imports the plant or the robot controller.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from joint_dsp.errors import JointDspError
from joint_dsp.gains import (DEFAULT_DERIVATIVE_FILTER_S, DEFAULT_PERIOD_S, JointGains,
                             JointPlantLinear, validate_gains)
from joint_dsp.kernel import (DEFAULT_GAIN_SWITCH_TIME_CONSTANT_S, FLAG_INPUT_CLIPPED,
                              FLAG_INVALID_INPUT, WIRE_REFUSED_Q1,
                              WIRE_REFUSED_Q2, WIRE_REFUSED_TAU, FrictionCompensation, JointLaw,
                              LawConfig, quantize_scalar)
from robot_bus import protocol as p
from robot_bus.node import (DEFAULT_HEARTBEAT_PERIOD_S, MISSING_CYCLES_TO_FAULT, Node,
                            Outgoing, PeerArming, Trace)

INVALID_INPUT_CYCLES_TO_BRAKE = 3
# COMMAND(k) normally arrives one cycle ahead of SENSORS(k); more lead than that (plus the
# cycles the clock ran since the last SENSORS) is a foreign sender
MAX_COMMAND_LEAD_CYCLES = 2
MAX_PENDING_COMMANDS = 4
# how far the first set-point after a start may lie from the measured link position,
# beyond one cycle's travel at peak velocity (a master starting from a stale readout)
FIRST_SETPOINT_ALLOWANCE_RAD = 5e-3
# the wire's quantization of a set-point, as slack on one cycle's travel
SETPOINT_SLACK_RAD = 4 * p.POSITION_LSB_RAD
# a reading beyond the position limits by more than this is no reading (the hard stops)
SENSOR_POSITION_MARGIN_RAD = 0.1
# ...or one further from the last reading than this many times the axis's peak velocity
# allows in the cycles since (the motor side swings on its spring), plus encoder noise
SENSOR_SPEED_FACTOR = 2.0
SENSOR_NOISE_ALLOWANCE_RAD = 1e-4
MIN_HEARTBEAT_PERIOD_MS = 10
# refused SENSORS that keep coming one cycle apart this often: the joint re-learns the cycle
RESYNC_SENSORS_FRAMES = 3
# objects that change what the axis does: written only while it is not driven
SAFETY_OBJECTS = frozenset({"motor_torque_limit_nm", "position_min_rad", "position_max_rad",
                            "control_mode"})
# the staged inertia interval of scheduled gains: NaN is "the axis's own range"
STAGED_INERTIA_UNSET = {"gains_inertia_min_kgm2": math.nan, "gains_inertia_max_kgm2": math.nan}

_S = p.JointState
# The joint's state machine: the only transitions it may take (docs/protocol.md).
# HOLD is latched: only NMT (pre-operational, stop) or a brake leaves it.
# STOPPED is final until NMT START (or reset node), which lead to PRE_OPERATIONAL
# (braked) first.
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
    max_velocity_rad_per_s: float = math.radians(180.0)   # bounds a set-point's step per cycle
    plant_linear: JointPlantLinear | None = None   # for gain validation; None: kernel checks only
    variant: str = "fixed"
    period_s: float = DEFAULT_PERIOD_S
    derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S
    gain_switch_time_constant_s: float = DEFAULT_GAIN_SWITCH_TIME_CONSTANT_S
    friction_compensation: FrictionCompensation = field(default_factory=FrictionCompensation)
    strict_passivity: bool = False
    pacing: str = "lockstep"
    timeout_s: float = 0.25                # silence of COMMAND / SENSORS that is a fault
    command_grace_s: float = 4e-4          # real time: wait this long for COMMAND(k)
    heartbeat_period_s: float = DEFAULT_HEARTBEAT_PERIOD_S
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


_REFUSED = object()   # a pending cycle whose COMMAND was refused: run it on the held set-point


class JointDspNode(Node):
    fault_record_columns = ("cycle", "t_ns", "state", "flags", "q1_rad", "q2_rad", "tau_nm",
                            "q2d_rad", "gravity_nm", "tau_m_nm", "q1_dot_rad_per_s",
                            "tau_dot_nm_per_s", "on_time")

    def __init__(self, config: JointNodeConfig, record: bool = False):
        super().__init__(heartbeat_period_s=config.heartbeat_period_s)
        if not 1 <= config.axis <= p.N_AXES:
            raise JointDspError(f"axis {config.axis} is not 1..{p.N_AXES}")
        self.config = config
        self.axis = config.axis
        self.node_id = config.axis
        self.name = f"joint-{config.axis}"
        self.state = p.JointState.PRE_OPERATIONAL
        self.control_mode = p.CONTROL_MODE_STATE_FEEDBACK
        self._reset_parameters()
        self._period_ns = int(round(config.period_s * 1e9))
        self._derive_timeouts()
        self._max_step_rad = config.max_velocity_rad_per_s * config.period_s
        lo, hi = config.position_limits_rad
        self._sensor_range_rad = (lo - SENSOR_POSITION_MARGIN_RAD, hi + SENSOR_POSITION_MARGIN_RAD)
        self._started = False                  # NMT START seen
        self._commands: dict = {}              # cycle16 -> (Command, payload) or _REFUSED
        # SENSORS waiting for their COMMAND, by cycle16: (frame, payload, arrival ns).  A
        # cycle runs when both halves are in (or late, on the held set-point), so a forged
        # frame for a cycle the master never commands just waits here and is dropped
        self._pending: dict[int, tuple[p.SensorsFrame, bytes, int]] = {}
        self._last_sensor_cycle: int | None = None   # cycle16 of the last SENSORS used
        self._last_sensors_data: bytes | None = None
        self._held: tuple[float, float, float] | None = None   # (q2d, g, q2d_dot) the law runs on
        self._target: tuple[float, float] | None = None   # the last accepted set-point
        self._target_cycle = 0
        self._before_track: tuple | None = None   # (target, cycle) before the last one
        self._last_command_ns: int | None = None
        self._last_sensors_ns: int | None = None
        self._invalid_inputs = 0
        self._last_reading: tuple[float, float, int] | None = None   # q1, q2, cycle
        self._commands_since_sensors = 0
        self._plant_arming = PeerArming(1)             # the plant's SENSORS, real time
        self._refused_run: tuple[int, int] | None = None   # (cycle16, count) of refused SENSORS
        self._last_answers: tuple = ()                      # MOTOR_TORQUE, STATUS last sent
        self._answered: tuple | None = None        # (cycle, state) they answered in
        self._last_command_data: bytes | None = None   # the COMMAND the law last ran on
        self._last_command_cycle: int | None = None    # the cycle it ran in
        self._cycle_full = 0
        self.record = record
        self.trace = Trace((
            "cycle", "q2d_rad", "gravity_nm", "q1_meas_rad", "q2_meas_rad", "tau_meas_nm",
            "tau_m_nm", "q1d_rad", "q1_dot_est_rad_per_s", "tau_dot_est_nm_per_s", "flags",
            "state"))

    def _reset_parameters(self) -> None:
        """The object dictionary's application part as at power-on (NMT reset node)."""
        self._staged = {"kp_nm_per_rad": math.nan, "kd_nms_per_rad": math.nan,
                        "kt_nm_per_rad": math.nan, "ks_nms_per_rad": math.nan}
        self._staged_inertia = dict(STAGED_INERTIA_UNSET)
        self.gains: JointGains | None = None
        self.law: JointLaw | None = None
        self._pending_config: LawConfig | None = None
        self.control_mode = p.CONTROL_MODE_STATE_FEEDBACK
        self.torque_limit_nm = self.config.motor_torque_rating_nm
        self.position_min_rad, self.position_max_rad = self.config.position_limits_rad

    # --- bus wiring ------------------------------------------------------------------
    def subscriptions(self):
        return {"robot": [p.NMT_ID, p.COMMAND_ID, p.SDO_REQUEST_BASE + self.node_id],
                "plant": [p.SENSORS_BASE + self.axis]}

    def next_deadline_ns(self):
        best = super().next_deadline_ns()           # called at every wake: no lists
        if self._pending:
            d = min(at for _s, _d, at in self._pending.values()) + self._command_wait_ns()
            if best is None or d < best:
                best = d
        state = self.state
        if (state == p.JointState.OPERATIONAL or state == p.JointState.HOLD) \
                and self._last_command_ns is not None:
            timeout_ns = self._command_timeout_ns()
            if state == p.JointState.OPERATIONAL:        # -> HOLD, the master is gone
                d = self._last_command_ns + timeout_ns
                if best is None or d < best:
                    best = d
            if self._last_sensors_ns is not None and self._master_outlived_plant():
                d = self._last_sensors_ns + timeout_ns   # -> BRAKED
                if best is None or d < best:
                    best = d
        return best

    def _master_outlived_plant(self) -> bool:
        """COMMANDs kept coming after the last SENSORS: the plant is what went silent.
        (COMMAND(k) lands a little after SENSORS(k); a master that died with the plant's
        last answer went quiet at about the same time.)"""
        return (self._last_command_ns is not None and self._last_sensors_ns is not None
                and self._last_command_ns - self._last_sensors_ns > self._command_timeout_ns() // 4)

    def current_cycle(self) -> int | None:
        return None if self._last_sensor_cycle is None else self._cycle_full

    def _command_wait_ns(self) -> int:
        """How long SENSORS(k) waits for COMMAND(k) before the cycle runs late: in real
        time the grace; in lockstep half the timeout, so a late answer reaches the plant
        before it gives the axis up (after the timeout)."""
        return self._wait_ns

    def _command_timeout_ns(self) -> int:
        return self._timeout_ns

    def _derive_timeouts(self) -> None:
        config = self.config
        if config.pacing == "realtime":
            self._wait_ns = int(config.command_grace_s * 1e9)
        else:
            self._wait_ns = int(config.timeout_s * 1e9) // 2
        # lockstep: a stalled cycle silences everybody; the master diagnoses first
        # (after timeout_s), the joints only when the master itself is gone
        factor = 2 if config.pacing == "lockstep" else 1
        self._timeout_ns = int(factor * config.timeout_s * 1e9)

    def on_timer(self, now_ns: int) -> None:
        super().on_timer(now_ns)
        due = [c for c, (_s, _d, at) in self._pending.items()
               if now_ns >= at + self._command_wait_ns()]
        if due:
            # COMMAND(k) did not come in time: run on the last valid set-point
            self.counters.late_frames += 1
            self._answer(min(due, key=self._pending_order), None, now_ns, on_time=False)
        if self.state not in (p.JointState.OPERATIONAL, p.JointState.HOLD):
            return
        timeout_ns = self._command_timeout_ns()
        commands_silent = (self._last_command_ns is not None
                           and now_ns - self._last_command_ns >= timeout_ns)
        sensors_silent = (self._last_sensors_ns is not None
                          and now_ns - self._last_sensors_ns >= timeout_ns)
        if sensors_silent and self._master_outlived_plant():
            # the master is alive and the plant is not: no sensors, no law
            self._enter(p.JointState.BRAKED, p.EmcyCode.COMMUNICATION_TIMEOUT, p.PLANT_NODE_ID,
                        now_ns, "sensors (plant) fell silent")
            self.send_brake(now_ns)
        elif commands_silent and self.state == p.JointState.OPERATIONAL:
            # no COMMAND (and with it, no SYNC, so no SENSORS either): the master is gone
            self._enter(p.JointState.HOLD, p.EmcyCode.COMMUNICATION_TIMEOUT,
                        p.CONTROLLER_NODE_ID, now_ns, "COMMAND (robot controller) fell silent")

    def stop(self, reason: str) -> None:
        self._enter_stopped(0)
        self.done = True

    def send_brake(self, now_ns: int, cycle: int | None = None) -> None:
        self.send("plant", p.MOTOR_TORQUE_BASE + self.axis,
                  p.encode_motor_torque(self._cycle_full if cycle is None else cycle, 0,
                                        p.MotorControl.BRAKE, 0.0), fd=True)

    def _set_state(self, state: p.JointState) -> bool:
        """Take a documented transition (JOINT_STATE_EDGES); False if it is not one."""
        if state == self.state:
            return True
        if state not in JOINT_STATE_EDGES[self.state]:
            return False
        if state not in (p.JointState.OPERATIONAL, p.JointState.HOLD):
            # the next start checks its set-point against the arm
            self._held = self._target = self._before_track = None
        self.state = state
        return True

    def _enter(self, state: p.JointState, code: p.EmcyCode, detail: int, now_ns: int,
               why: str) -> None:
        """A safe state because something failed: EMCY and the fault record."""
        if state != self.state and self._set_state(state):
            self.emcy(code, state, self._cycle_full, detail, now_ns)
            self.fault(why, now_ns)

    def _enter_stopped(self, now_ns: int) -> None:
        self._set_state(p.JointState.STOPPED)
        self.nmt_state = p.NmtState.STOPPED
        self._started = False
        self._commands.clear()
        self._pending.clear()
        self._last_sensor_cycle = self._last_reading = None     # the cycle count is re-learnt after a restart
        self._answered = None
        self.send_brake(now_ns)
        self.send("robot", p.HEARTBEAT_BASE + self.node_id, p.encode_heartbeat(p.NmtState.STOPPED))

    # --- frames ----------------------------------------------------------------------
    def on_frame(self, role: str, arbitration_id: int, data: bytes, now_ns: int) -> None:
        if role == "plant" and arbitration_id == p.SENSORS_BASE + self.axis:
            self._on_sensors(data, now_ns)
        elif role == "robot" and arbitration_id == p.COMMAND_ID:
            self._on_command(data, now_ns)
        elif role == "robot" and arbitration_id == p.SDO_REQUEST_BASE + self.node_id:
            self._on_sdo(data, now_ns)
        elif role == "robot" and arbitration_id == p.NMT_ID:
            self._on_nmt(data, now_ns)
        else:
            self.counters.reject("unexpected COB-ID")

    def _on_command(self, data: bytes, now_ns: int) -> None:
        if self.state == p.JointState.STOPPED:
            return                         # CiA 301 stopped: no process data
        try:
            command = p.decode_command(data)
        except p.FrameLengthError:
            self.counters.reject("COMMAND length")
            self.emcy(p.EmcyCode.FRAME_LENGTH, self.state, self._cycle_full, p.COMMAND_ID, now_ns)
            return
        except p.ProtocolError:
            self.counters.reject("COMMAND value")
            self.emcy(p.EmcyCode.FRAME_RANGE, self.state, self._cycle_full, self.axis, now_ns)
            return
        c16 = command.cycle16
        if self._last_sensor_cycle is not None:
            d = p.cycle_delta(c16, self._cycle_full)
            if d == 0 and c16 not in self._pending and self._last_command_data is not None \
                    and self._last_command_cycle == self._cycle_full \
                    and data != self._last_command_data:
                # another COMMAND for the cycle that just ran on the first: a second
                # sender; trust neither from here on
                self.counters.reject("COMMAND conflict")
                self.emcy(p.EmcyCode.FRAME_CONFLICT, self.state, self._cycle_full, p.COMMAND_ID,
                          now_ns)
                if self._before_track is not None and self.state == p.JointState.OPERATIONAL:
                    # what the law runs on moves on at most one step a cycle toward it
                    self._target, self._target_cycle = self._before_track
                    self._before_track = None
                return
            if d < 0 or (d == 0 and c16 not in self._pending):
                # for a cycle whose law already ran (or older)
                self.counters.reject("COMMAND duplicate" if data == self._last_command_data
                                     else "COMMAND stale")
                return
            # the master's cycle runs on while the plant's SENSORS are missing
            silent_cycles = max(0, now_ns - (self._last_sensors_ns or now_ns)) // self._period_ns
            if d > MAX_COMMAND_LEAD_CYCLES + silent_cycles:
                self.counters.reject("COMMAND from the future")
                self.emcy(p.EmcyCode.FRAME_STALE, self.state, self._cycle_full, p.COMMAND_ID,
                          now_ns)
                return
        pending = self._commands.get(c16)
        if pending is _REFUSED:
            self.counters.reject("COMMAND conflict")
            return
        if pending is not None:
            if pending[1] == data:
                self.counters.reject("COMMAND duplicate")
                return
            # two different set-points for one cycle: a second sender; trust neither
            self._commands[c16] = _REFUSED
            self.counters.reject("COMMAND conflict")
            self.emcy(p.EmcyCode.FRAME_CONFLICT, self.state, self._cycle_full, p.COMMAND_ID,
                      now_ns)
        else:
            if self._pending_config is not None:    # committed gains take effect from here
                self.law.set_config(self._pending_config)
                self._pending_config = None
            self._commands[c16] = (command, bytes(data))
            self._last_command_ns = now_ns
            self._commands_since_sensors += 1
            if (self.config.pacing == "realtime"
                    and self._commands_since_sensors > MISSING_CYCLES_TO_FAULT
                    and self._plant_arming.armed(0, self._commands_since_sensors)
                    and self.state in (p.JointState.OPERATIONAL, p.JointState.HOLD)):
                # the master's cycles go on, the plant's SENSORS do not come
                self._enter(p.JointState.BRAKED, p.EmcyCode.COMMUNICATION_TIMEOUT,
                            p.PLANT_NODE_ID, now_ns,
                            f"sensors (plant) missing for {MISSING_CYCLES_TO_FAULT} cycles")
                self.send_brake(now_ns)
            while len(self._commands) > MAX_PENDING_COMMANDS:   # bounded: drop the oldest
                del self._commands[next(iter(self._commands))]
        if c16 in self._pending:
            self._answer(c16, self._commands.pop(c16, None), now_ns, on_time=True)

    def _on_sensors(self, data: bytes, now_ns: int) -> None:
        try:
            sensors = p.decode_sensors(data)
        except p.ProtocolError as exc:
            self.reject_malformed("SENSORS", exc)
            return
        if self.state == p.JointState.STOPPED:
            # stopped: keep the brake engaged, no law, no STATUS
            self.send_brake(now_ns, sensors.cycle16)
            return
        c16 = sensors.cycle16
        if self._last_sensor_cycle is not None:
            d = p.cycle_delta(c16, self._cycle_full)
            refusal = self._sensors_refusal(d, data, now_ns)
            if refusal is not None and not self._resync(c16, refusal):
                self._refuse_sensors(refusal, c16, now_ns)
                return
        waiting = self._pending.get(c16)
        if waiting is not None:            # a second reading for a cycle not yet run
            self._refuse_sensors("SENSORS duplicate" if waiting[1] == data
                                 else "SENSORS conflict", c16, now_ns)
            return
        self._refused_run = None
        self._last_sensors_ns = now_ns
        self._commands_since_sensors = 0
        self._plant_arming.kept(0, True)
        self._pending[c16] = (sensors, bytes(data), now_ns)
        while len(self._pending) > MAX_PENDING_COMMANDS:          # bounded: drop the oldest
            del self._pending[next(iter(self._pending))]
        if c16 in self._commands or self.law is None:
            # before gains there is no law to wait for: answer (braked) at once
            self._answer(c16, self._commands.pop(c16, None), now_ns, on_time=True)
        # else: COMMAND(k) may come after SENSORS(k); NMT START travels before COMMAND on
        # the robot bus, never after

    def _pending_order(self, c16: int) -> int:
        """Which waiting SENSORS runs first: the next cycle; before any, the oldest."""
        if self._last_sensor_cycle is None:
            return self._pending[c16][2]
        return p.cycle_delta(c16, self._cycle_full)

    def _answer(self, c16: int, entry, now_ns: int, on_time: bool) -> None:
        """Run cycle ``c16`` with its SENSORS (waiting) and COMMAND (``entry``; None: on
        the held set-point), after any older cycle still waiting (late, on the held one)."""
        sensors, data, _at = self._pending.pop(c16)
        if self._last_sensor_cycle is not None:
            for older in sorted((c for c in self._pending
                                 if 0 < p.cycle_delta(c, self._cycle_full)
                                 < p.cycle_delta(c16, self._cycle_full)),
                                key=self._pending_order):
                if older in self._pending:
                    self.counters.late_frames += 1
                    self._answer(older, None, now_ns, on_time=False)
            d = p.cycle_delta(c16, self._cycle_full)
            if d > 1:
                self.counters.missed_cycles += d - 1
            self._cycle_full += d
        else:
            self._cycle_full = c16
        self._last_sensor_cycle = c16
        self._last_sensors_data = data
        # what is for cycles already passed can never be used
        for key in [c for c in self._commands if p.cycle_delta(c, self._cycle_full) < 0]:
            del self._commands[key]
        for key in [c for c in self._pending if p.cycle_delta(c, self._cycle_full) <= 0
                    or (self.config.pacing == "lockstep"
                        and p.cycle_delta(c, self._cycle_full) > 1)]:
            del self._pending[key]
        self._run(sensors, data, entry, now_ns, on_time)

    def _sensors_refusal(self, d: int, data: bytes, now_ns: int) -> str | None:
        """Why SENSORS, ``d`` cycles after the last one, cannot be the plant's next."""
        if d == 0:
            return "SENSORS duplicate" if data == self._last_sensors_data else "SENSORS conflict"
        if d < 0:
            return "SENSORS stale"
        if self.config.pacing == "lockstep":
            # the plant samples k+1 only once every joint answered k: never a cycle skipped
            return "SENSORS from the future" if d > 1 else None
        # real time: no further ahead than the clock has run (half a cycle of jitter)
        silent_ns = now_ns - self._last_sensors_ns
        if d > 1 + (silent_ns + self._period_ns // 2) // self._period_ns:
            return "SENSORS from the future"
        return None

    def _resync(self, cycle16: int, refusal: str) -> bool:
        """Re-learn the plant's cycle from SENSORS that keep coming, one cycle apart, and
        keep being refused: this joint's count is what is wrong (a forged first frame,
        frames lost in lockstep), not theirs."""
        if refusal in ("SENSORS duplicate", "SENSORS conflict"):
            return False
        run = self._refused_run
        count = run[1] + 1 if run is not None and (run[0] + 1) & 0xFFFF == cycle16 else 1
        self._refused_run = (cycle16, count)
        if count < RESYNC_SENSORS_FRAMES:
            return False
        self.counters.cycle_relearnt += 1
        self._pending.clear()
        self._last_sensor_cycle = self._last_reading = None        # this frame starts the count again
        self._refused_run = None
        return True

    def _refuse_sensors(self, refusal: str, c16: int, now_ns: int) -> None:
        self.counters.reject(refusal)
        if refusal == "SENSORS duplicate":
            return                     # a repetition of what was answered: harmless
        code = p.EmcyCode.FRAME_CONFLICT if refusal == "SENSORS conflict" else \
            p.EmcyCode.FRAME_STALE
        self.emcy(code, self.state, self._cycle_full, p.SENSORS_BASE + self.axis, now_ns)
        if refusal == "SENSORS conflict" and self._answered == (self._cycle_full, self.state) \
                and self._last_sensor_cycle == c16:
            # two readings for the cycle just answered, one from a second sender: answer
            # it again, in case the first answer went out before its peers expected it
            self.outbox.extend(self._last_answers)

    def _measured(self, sensors: p.SensorsFrame, now_ns: int) -> tuple[float, float, float, tuple]:
        """(q1, q2, tau) as the law may use them, then the readings as received.  NaN
        for a reading that cannot be one (the wire's invalid or saturation value, a
        position beyond the hard stops or further from the last reading than the axis
        can move since); the kernel answers NaN with zero torque and its invalid-input
        flag."""
        lo, hi = self._sensor_range_rad
        q1, q2, tau = readings = sensors.readings
        reach = None
        if self._last_reading is not None:
            cycles = max(1, self._cycle_full - self._last_reading[2])
            reach = cycles * SENSOR_SPEED_FACTOR * self._max_step_rad + SENSOR_NOISE_ALLOWANCE_RAD
        implausible = False
        if not lo <= q1 <= hi or p.is_implausible_raw(sensors.q1_raw, 32) or (
                reach is not None and abs(q1 - self._last_reading[0]) > reach):
            q1, implausible = math.nan, True
        if not lo <= q2 <= hi or p.is_implausible_raw(sensors.q2_raw, 32) or (
                reach is not None and abs(q2 - self._last_reading[1]) > reach):
            q2, implausible = math.nan, True
        if not (implausible or math.isnan(q1) or math.isnan(q2)):
            self._last_reading = (q1, q2, self._cycle_full)
        if not math.isfinite(tau) or p.is_implausible_raw(sensors.tau_raw, 32):
            tau, implausible = math.nan, True
        if implausible:
            self.counters.reject("SENSORS implausible")
            self.emcy(p.EmcyCode.FRAME_RANGE, self.state, self._cycle_full,
                      p.SENSORS_BASE + self.axis, now_ns)
        return q1, q2, tau, readings

    # --- the cycle -------------------------------------------------------------------
    def _accept_setpoint(self, q2d: float, q2_meas: float, now_ns: int,
                         q2d_dot: float = 0.0) -> bool:
        """Within the limits and reachable at the axis's peak velocity since the last
        accepted one (the first after a start: from where the arm is), its velocity
        feed-forward within the peak velocity."""
        if (not self.position_min_rad <= q2d <= self.position_max_rad
                or abs(q2d_dot) > self.config.max_velocity_rad_per_s):
            self.counters.reject("set-point out of range")
            self.emcy(p.EmcyCode.SETPOINT_OUT_OF_RANGE, self.state, self._cycle_full, self.axis,
                      now_ns)
            return False
        if self._target is not None:
            cycles = max(1, self._cycle_full - self._target_cycle)
            reachable = abs(q2d - self._target[0]) <= cycles * self._max_step_rad + SETPOINT_SLACK_RAD
        else:
            reachable = abs(q2d - q2_meas) <= self._max_step_rad + FIRST_SETPOINT_ALLOWANCE_RAD
        if not reachable:
            self.counters.reject("set-point jump")
            self.emcy(p.EmcyCode.SETPOINT_JUMP, self.state, self._cycle_full, self.axis, now_ns)
        return reachable

    def _track(self, target: tuple[float, float]) -> None:
        """Take an accepted set-point.  The law's own set-point follows it at most one
        cycle's travel per cycle: after cycles held (refused frames, lost ones) it catches
        up at peak velocity instead of jumping."""
        self._before_track = (self._target, self._target_cycle) if self._target else None
        self._target, self._target_cycle = target, self._cycle_full
        if self._held is None:
            self._held = target
        else:
            self._track_from(self._held, target)

    def _follow(self, command: p.Command, q2_meas: float, now_ns: int) -> None:
        """The state and set-point this cycle's COMMAND asks for, where they are allowed."""
        a = self.axis - 1
        if not command.enabled(self.axis):
            self._set_state(p.JointState.PRE_OPERATIONAL)
            return
        target = (command.q2d_rad[a], command.gravity_nm[a], command.q2d_dot_rad_per_s[a])
        if command.mode == p.CommandMode.TRACK and self.state in (p.JointState.PRE_OPERATIONAL,
                                                                  p.JointState.OPERATIONAL):
            if self._accept_setpoint(target[0], q2_meas, now_ns, target[2]):
                if self.state == p.JointState.PRE_OPERATIONAL:
                    self.law.reset()      # fresh filters: no derivative from before the brake
                self._set_state(p.JointState.OPERATIONAL)
                self._track(target)
            elif self.state == p.JointState.OPERATIONAL and self._held != self._target:
                self._catch_up()      # the refused one is not followed; the last one is
        elif command.mode == p.CommandMode.HOLD:
            if self._held is None and self._accept_setpoint(target[0], q2_meas, now_ns):
                self._track(target)
            if self._held is not None:
                self._set_state(p.JointState.HOLD)

    def _catch_up(self) -> None:
        """A cycle without a new set-point: keep closing in on the last accepted one."""
        if self._held is not None and self._target is not None:
            self._track_from(self._held, self._target)

    def _track_from(self, held, target) -> None:
        if abs(target[0] - held[0]) <= self._max_step_rad:
            self._held = target
        else:
            self._held = (held[0] + math.copysign(self._max_step_rad, target[0] - held[0]),
                          target[1], target[2])

    def _run(self, sensors: p.SensorsFrame, data: bytes, entry, now_ns: int,
             on_time: bool) -> None:
        cycle = self._cycle_full
        q1, q2, tau, readings = self._measured(sensors, now_ns)
        if (entry is not None and entry is not _REFUSED and self._started
                and self.law is not None
                and self.state in (p.JointState.PRE_OPERATIONAL, p.JointState.OPERATIONAL,
                                   p.JointState.HOLD)):
            self._follow(entry[0], q2, now_ns)
        elif self.state == p.JointState.OPERATIONAL and self._held != self._target:
            self._catch_up()          # no new set-point this cycle (late, refused)
        if entry is not None and entry is not _REFUSED:
            self._last_command_data = entry[1]
            self._last_command_cycle = cycle
        setpoint = self._held
        running = (self.state in (p.JointState.OPERATIONAL, p.JointState.HOLD)
                   and setpoint is not None and self.law is not None)
        self.counters.cycles += 1
        self.window.record(on_time and running)
        if not running:
            self._send_answers(p.encode_motor_torque(cycle, 0, p.MotorControl.BRAKE, 0.0),
                               p.encode_status(cycle, self.state, 0, q2, tau, 0.0))
            self.record_cycle((cycle, now_ns, int(self.state), 0, q1, q2, tau, math.nan,
                               math.nan, 0.0, math.nan, math.nan, int(on_time)))
            self._record(cycle, math.nan, math.nan, readings, None)
            return
        q2d, g, q2d_dot = setpoint
        state = self.state
        if state != p.JointState.OPERATIONAL:
            q2d_dot = 0.0           # holding: a set-point that stands still
        answers = None
        if self.law.variant == "fixed":
            # the embedded way: the wire carries the kernel's own formats (positions
            # Q7.24, plant torques Q15.16), so the received payload goes into the kernel
            # and its integers into the answers (jlw_step); refused readings go in as
            # the invalid value
            quantize = quantize_scalar
            (q2d_q, c1), (g_q, c2) = quantize("q2d", q2d), quantize("g", g)
            v_q, c3 = quantize("q2d_dot", q2d_dot)
            refused = ((q1 != q1) * WIRE_REFUSED_Q1 | (q2 != q2) * WIRE_REFUSED_Q2
                       | (tau != tau) * WIRE_REFUSED_TAU)
            out, *answers = self.law.step_wire(data, cycle & 0xFFFF, int(state), refused,
                                               q2d_q, g_q,
                                               FLAG_INPUT_CLIPPED if c1 or c2 or c3 else 0, v_q)
        else:
            out = self.law.step(q1, q2, tau, q2d, g, q2d_dot)
        if out.flags & FLAG_INVALID_INPUT:
            self._invalid_inputs += 1
            if self._invalid_inputs >= INVALID_INPUT_CYCLES_TO_BRAKE:
                self._enter(p.JointState.BRAKED, p.EmcyCode.INVALID_SENSOR_INPUT, self.axis,
                            now_ns, f"invalid sensor input for {self._invalid_inputs} cycles")
        else:
            self._invalid_inputs = 0
        braked = self.state == p.JointState.BRAKED
        tau_m = 0.0 if braked else out.tau_m_nm
        if answers is None or self.state != state:
            # the float variant, or this cycle braked the joint: the codec answers
            control = p.MotorControl.BRAKE if braked else 0
            answers = (p.encode_motor_torque(cycle, out.flags, control, tau_m),
                       p.encode_status(cycle, self.state, out.flags, q2, tau, tau_m))
        self._send_answers(*answers)
        self.record_cycle((cycle, now_ns, int(self.state), out.flags, q1, q2, tau, q2d, g, tau_m,
                           out.q1_dot_rad_per_s, out.tau_dot_nm_per_s, int(on_time)))
        self._record(cycle, q2d, g, readings, out)

    def _send_answers(self, motor_torque: bytes, status: bytes) -> None:
        """MOTOR_TORQUE(k) to the plant, then STATUS(k) to the controller."""
        self._answered = (self._cycle_full, self.state)
        self._last_answers = (Outgoing("plant", p.MOTOR_TORQUE_BASE + self.axis, motor_torque,
                                       True),
                              Outgoing("robot", p.STATUS_BASE + self.axis, status, True))
        self.outbox.extend(self._last_answers)

    def _record(self, cycle, q2d, g, readings, out) -> None:
        if not self.record:
            return
        if out is None:
            self.trace.append((cycle, q2d, g, *readings, 0.0, math.nan, math.nan, math.nan, 0,
                               int(self.state)))
        else:
            self.trace.append((cycle, q2d, g, *readings, out.tau_m_nm, out.q1d_rad,
                               out.q1_dot_rad_per_s, out.tau_dot_nm_per_s, out.flags,
                               int(self.state)))

    # --- NMT and SDO -----------------------------------------------------------------
    def _on_nmt(self, data: bytes, now_ns: int) -> None:
        command = self.nmt_for_me(data)
        if command == p.NmtCommand.START:
            if self.law is None:
                self.emcy(p.EmcyCode.PARAMETER_REFUSED, self.state, self._cycle_full, 0xFFFF,
                          now_ns)
                return
            if self.state == p.JointState.STOPPED:
                self._set_state(p.JointState.PRE_OPERATIONAL)   # braked until a TRACK COMMAND
            if not self._started:     # the master starts its cycles: learn them afresh
                self._last_sensor_cycle = self._last_reading = None
                self._pending.clear()
            self._started = True
            self.nmt_state = p.NmtState.OPERATIONAL
        elif command == p.NmtCommand.STOP:
            self._enter_stopped(now_ns)
            if self.config.exit_on_stop and data[1] == 0:
                self.done = True   # the master ends the run for all; stopped alone, it waits
        elif command in (p.NmtCommand.PRE_OPERATIONAL, p.NmtCommand.RESET_NODE):
            if command == p.NmtCommand.PRE_OPERATIONAL and self.state == p.JointState.STOPPED:
                return        # a stop is final: only NMT START (or a reset) ends it
            self._started = False
            self._set_state(p.JointState.PRE_OPERATIONAL)
            self.nmt_state = p.NmtState.PRE_OPERATIONAL
            if command == p.NmtCommand.RESET_NODE:   # back to the power-on parameters
                self._reset_parameters()
                self._commands.clear()
                self._pending.clear()
                self.send("robot", p.HEARTBEAT_BASE + self.node_id,
                          p.encode_heartbeat(p.NmtState.BOOT_UP))

    def _sdo_reply(self, data: bytes) -> None:
        self.send("robot", p.SDO_RESPONSE_BASE + self.node_id, data)

    def _on_sdo(self, data: bytes, now_ns: int) -> None:
        if self.state == p.JointState.STOPPED:
            return                         # CiA 301 stopped: only NMT is served
        try:
            req = p.decode_sdo(data)
        except p.FrameLengthError:
            self.counters.reject("SDO length")
            return
        except p.ProtocolError:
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
            value = self._read(obj.name)
            try:
                reply = p.encode_sdo_upload_response(obj, value)
            except p.ProtocolError:          # nothing written yet (a staged gain)
                reply = p.encode_sdo_abort(obj.index, obj.subindex, p.SdoAbort.NO_DATA)
            self._sdo_reply(reply)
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
        u32 = 0xFFFFFFFF
        friction = self.config.friction_compensation
        values = {
            "heartbeat_period_ms": self.heartbeat_period_ns // 1_000_000,
            "control_mode": self.control_mode,
            "motor_torque_limit_nm": self.torque_limit_nm,
            "position_min_rad": self.position_min_rad,
            "position_max_rad": self.position_max_rad,
            "stiffness_nm_per_rad": self.config.stiffness_nm_per_rad,
            "derivative_filter_s": self.config.derivative_filter_s,
            "period_us": round(self.config.period_s * 1e6),
            "friction_coulomb_nm": friction.coulomb_nm,
            "friction_torque_dependent": friction.torque_dependent,
            "friction_viscous_nms_per_rad": friction.viscous_nms_per_rad,
            "friction_velocity_band_rad_per_s": friction.velocity_band_rad_per_s,
            "cycles_run": min(c.cycles, u32), "late_frames": min(c.late_frames, u32),
            "missed_cycles": min(c.missed_cycles, u32),
            "rejected_frames": min(c.rejected_frames, u32),
            "success_rate_percent": round(self.window.success_rate * 100),
        }
        if name in self._staged:
            # the active gains once committed, else what is staged so far (NaN: nothing)
            return getattr(self.gains, name) if self.gains is not None else self._staged[name]
        if name in self._staged_inertia:
            return self._staged_inertia[name]
        return values[name]

    def _write(self, name: str, value, now_ns: int) -> int | None:
        """Apply one SDO write; None or an abort code (CiA 301)."""
        if name in SAFETY_OBJECTS and self.nmt_state == p.NmtState.OPERATIONAL:
            # limits and mode change only while the axis is not driven; gains have the
            # staged commit, which checks the whole set
            return p.SdoAbort.DEVICE_STATE
        if name in self._staged:
            if not math.isfinite(value):
                return p.SdoAbort.VALUE_RANGE
            self._staged[name] = float(value)
            return None
        if name in self._staged_inertia:
            if not (math.isfinite(value) and value > 0):
                return p.SdoAbort.VALUE_RANGE
            self._staged_inertia[name] = float(value)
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
            if 0 < value < MIN_HEARTBEAT_PERIOD_MS:      # 0 switches it off (CiA 301)
                return p.SdoAbort.VALUE_TOO_LOW
            self.heartbeat_period_ns = int(value) * 1_000_000
            return None
        if name == "motor_torque_limit_nm":
            rating = self.config.motor_torque_rating_nm
            if not math.isfinite(value):
                return p.SdoAbort.VALUE_RANGE
            if value > rating:
                return p.SdoAbort.VALUE_TOO_HIGH
            if value <= 0:
                return p.SdoAbort.VALUE_TOO_LOW
            self.torque_limit_nm = float(value)
            return self._apply_law() if self.gains is not None else None
        if name in ("position_min_rad", "position_max_rad"):
            lo, hi = self.config.position_limits_rad
            if not lo - 1e-6 <= value <= hi + 1e-6:
                return p.SdoAbort.VALUE_RANGE
            if name == "position_min_rad":
                if value >= self.position_max_rad:
                    return p.SdoAbort.MAX_LESS_THAN_MIN
                self.position_min_rad = float(value)
            else:
                if value <= self.position_min_rad:
                    return p.SdoAbort.MAX_LESS_THAN_MIN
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
        interval, self._staged_inertia = self._staged_inertia, dict(STAGED_INERTIA_UNSET)
        if self.config.plant_linear is not None:
            # scheduled gains are proven only where they are used
            plant = self.config.plant_linear.within(interval["gains_inertia_min_kgm2"],
                                                    interval["gains_inertia_max_kgm2"])
            if plant is None:
                self.failure = (f"gains refused: staged inertia interval "
                                f"[{interval['gains_inertia_min_kgm2']:g}, "
                                f"{interval['gains_inertia_max_kgm2']:g}] kg m^2 is empty or "
                                f"outside the axis's own range")
                return p.SdoAbort.VALUE_RANGE
            try:
                validate_gains(plant, gains,
                               strict_passivity=self.config.strict_passivity,
                               period_s=self.config.period_s,
                               derivative_filter_s=self.config.derivative_filter_s)
            except (JointDspError, ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
                # absurd values (float32 allows 3e38) break the analysis: refused the same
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
        except (JointDspError, ArithmeticError, ValueError) as exc:
            self.failure = f"gains refused by the kernel: {exc}"
            return p.SdoAbort.VALUE_RANGE
        return None

    def _law_config(self) -> LawConfig:
        return LawConfig(gains=self.gains, stiffness_nm_per_rad=self.config.stiffness_nm_per_rad,
                        motor_torque_limit_nm=self.torque_limit_nm,
                        friction_compensation=self.config.friction_compensation,
                        derivative_filter_s=self.config.derivative_filter_s,
                        period_s=self.config.period_s,
                        gain_switch_time_constant_s=self.config.gain_switch_time_constant_s)

    def report(self) -> dict:
        r = super().report()
        r.update(axis=self.axis, state=self.state.name,
                 gains=None if self.gains is None else vars(self.gains).copy())
        return r
