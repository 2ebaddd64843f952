"""The robot controller node: the bus master.

Start-up: wait for every joint's and the plant's heartbeat, upload each
joint's limits, control mode and gains through SDO (gains staged, then
committed: a joint refuses gains that break its stability conditions), then
NMT START.  Cycle k: SYNC(k), then COMMAND(k) with every axis's q2d(t_k) and
g(q2d) (eq. 6 feed-forward), then collect STATUS(k) of every joint.

- lockstep: SYNC(k+1) as soon as all seven STATUS(k) are in;
- real time: SYNC on absolute deadlines t0 + k T; a STATUS after its
  cycle's deadline is late, one that never comes is missed.

Faults: a joint that stops answering (lockstep: ``timeout_s``; real time:
``missing_cycles_to_fault`` cycles in a row, counted once it has kept the cycle,
``robot_bus.node.PeerArming``), or a joint whose STATUS shows
it left OPERATIONAL on two cycles in a row.  Then every joint is commanded
to HOLD for ``hold_after_fault_s``, NMT STOP follows and the node exits with
``EXIT_FAULT`` naming the failed node: the joint, or the plant when no joint
answers at all (their sensors come from it), and the cause a joint's EMCY
gives.  An EMCY alone is a report, never a fault: anyone on the bus can send
one, and what it reports shows in the sender's STATUS.  Never imports the
plant.
"""
from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from joint_dsp.gains import DEFAULT_PERIOD_S, JointGains
from robot_bus import protocol as p
from robot_bus.node import (DEFAULT_HEARTBEAT_PERIOD_S, EMCY_LOG_LENGTH,
                            MISSING_CYCLES_TO_FAULT, Node, PeerArming, Trace)
from robot_controller.central import CentralTerms, GainSchedule, ScheduledGains
from robot_controller.trajectory import Trajectory

EXIT_OK = 0
EXIT_FAULT = 3
EXIT_CONFIG = 4
# a STATUS must show a joint out of OPERATIONAL this often in a row before it is a
# fault: one forged STATUS must not stop the robot
LEFT_OPERATIONAL_CYCLES = 2


def node_name(node_id: int) -> str:
    if node_id in p.JOINT_NODE_IDS:
        return f"joint-{node_id}"
    return {p.PLANT_NODE_ID: "plant", p.CONTROLLER_NODE_ID: "robot-controller"}.get(
        node_id, f"node 0x{node_id:02x}")


@dataclass(frozen=True)
class JointSetup:
    """What the controller uploads to one joint (SI units; sent as float32)."""

    gains: JointGains
    motor_torque_limit_nm: float
    position_limits_rad: tuple[float, float]
    control_mode: int = p.CONTROL_MODE_STATE_FEEDBACK
    # scheduled gains: the link-inertia interval they are for (the joint checks them there)
    gains_inertia_interval_kgm2: tuple[float, float] | None = None

    def sdo_writes(self) -> list[tuple[p.SdoObject, float]]:
        o = p.JOINT_OBJECT_BY_NAME
        return [(o["control_mode"], self.control_mode),
                (o["motor_torque_limit_nm"], self.motor_torque_limit_nm),
                (o["position_min_rad"], self.position_limits_rad[0]),
                (o["position_max_rad"], self.position_limits_rad[1]),
                *gain_upload_writes(self.gains, self.gains_inertia_interval_kgm2)]


def gain_upload_writes(gains: JointGains, inertia_interval_kgm2: tuple[float, float] | None = None
                       ) -> list[tuple[p.SdoObject, float]]:
    """The SDO writes that stage and commit one gain set (and its inertia interval)."""
    o = p.JOINT_OBJECT_BY_NAME
    interval = [] if inertia_interval_kgm2 is None else [
        (o["gains_inertia_min_kgm2"], inertia_interval_kgm2[0]),
        (o["gains_inertia_max_kgm2"], inertia_interval_kgm2[1])]
    return [*interval,
            (o["kp_nm_per_rad"], gains.kp_nm_per_rad), (o["kd_nms_per_rad"], gains.kd_nms_per_rad),
            (o["kt_nm_per_rad"], gains.kt_nm_per_rad), (o["ks_nms_per_rad"], gains.ks_nms_per_rad),
            (o["commit_gains"], 1)]


# While cycling one SDO step goes out per joint and cycle, just before SYNC: an upload
# requested at cycle k commits before SYNC(k + writes - 1) and runs from that COMMAND.
SCHEDULED_UPLOAD_CYCLES = len(gain_upload_writes(JointGains(0, 0, 0, 0), (1.0, 1.0))) - 1


def wire_gains(gains: JointGains) -> JointGains:
    """The gains a joint runs after the float32 parameter service."""
    return JointGains(*(p.float32(v) for v in (gains.kp_nm_per_rad, gains.kd_nms_per_rad,
                                               gains.kt_nm_per_rad, gains.ks_nms_per_rad)))


@dataclass(frozen=True)
class ControllerConfig:
    period_s: float = DEFAULT_PERIOD_S
    pacing: str = "lockstep"
    n_cycles: int | None = 3000          # None: run until stopped
    timeout_s: float = 0.25              # lockstep: silence that is a fault
    missing_cycles_to_fault: int = MISSING_CYCLES_TO_FAULT   # real time
    startup_timeout_s: float = 30.0      # heartbeats and SDO answers
    hold_after_fault_s: float = 0.1
    progress_interval_s: float = 0.25
    expect_plant: bool = True
    # COMMAND's velocity and inverse-dynamics torque feed-forward (off: the paper's law)
    feedforward: bool = False


class ControllerNode(Node):
    name = "robot-controller"
    node_id = p.CONTROLLER_NODE_ID
    fault_record_columns = ("cycle", "t_ns", "phase", "missing_mask",
                            *(f"q2d_{a}_rad" for a in p.JOINT_NODE_IDS),
                            *(f"q2_{a}_rad" for a in p.JOINT_NODE_IDS),
                            *(f"state_{a}" for a in p.JOINT_NODE_IDS))

    def __init__(self, central: CentralTerms, trajectory: Trajectory,
                 setups: Sequence[JointSetup], config: ControllerConfig = ControllerConfig(),
                 progress: Callable[[dict], None] | None = None, record: bool = False,
                 bus_time_of: Callable[[int, bool], float] | None = None,
                 gain_changes: Sequence[tuple[float, int, JointGains]] = (),
                 commands: Sequence = (), schedules: dict[int, GainSchedule] | None = None):
        super().__init__()
        # (time_s, axis, gains): uploads requested while running
        self._gain_changes = sorted(gain_changes, key=lambda c: c[0])
        # the scenario's mode changes and NMT commands (robot_emu.config.TimelineCommand)
        self._commands = sorted(commands, key=lambda c: c.at_s)
        self._mode = p.CommandMode.TRACK
        self._hold_commanded = False           # HOLD is latched: from then on it is expected
        self._nmt_released: set[int] = set()   # joints an NMT command took out of OPERATIONAL
        self.cycle_latency_us: list[float] = []   # SYNC(k) sent -> last STATUS(k), a cycle
        self.gain_requests: list[dict] = []
        self._sdo_ready: set[int] = set()
        self._sdo_retried: dict[int, tuple[int, int]] = {}   # node -> object asked again
        if len(setups) != p.N_AXES:
            raise p.RobotBusError(f"need a JointSetup for each of {p.N_AXES} axes, got {len(setups)}")
        self.central = central
        self.trajectory = trajectory
        self.setups = list(setups)
        # gains scheduled on m_ii(q2d) (Fig. 7): the start-up upload takes each scheduled
        # axis's gains at q2d(0), later ones go out ahead of the cycle they are for
        self._scheduled = ScheduledGains(schedules or {}, trajectory.sample,
                                         central.link_inertia_kgm2, config.period_s,
                                         SCHEDULED_UPLOAD_CYCLES)
        for axis in self._scheduled.schedules:
            first = self._scheduled.initial(axis)
            self.setups[axis] = replace(self.setups[axis], gains=first.gains,
                                        gains_inertia_interval_kgm2=first.inertia_interval_kgm2)
        self.config = config
        self.progress = progress
        self.bus_time_of = bus_time_of
        self.phase = "boot"
        self.cycle = -1
        self.heard: set[int] = set()
        self._sdo_queue: dict[int, list] = {}
        self._phase_started_ns = 0
        self._cycle_sent_ns = 0
        self._next_sync_ns = 0
        self._t0_ns = 0
        self.status: dict[int, p.Status] = {}      # axis -> STATUS of the current cycle
        self._previous_status: dict[int, p.Status] = {}
        self._untrusted: set[int] = set()          # axes whose STATUS came twice, differing
        self._missing_in_a_row = np.zeros(p.N_AXES, dtype=int)
        self._arming = PeerArming(p.N_AXES)
        self._q2d = np.zeros(p.N_AXES)
        self._q2d_wire = np.zeros(p.N_AXES)
        self._hold_until_cycle: int | None = None
        self._expected: set[int] = set(p.JOINT_NODE_IDS)
        self._seen_operational: set[int] = set()
        self.emcy_received: list[dict] = []
        self.record = record
        self.trace = Trace((
            "cycle", "q2d_rad", "gravity_nm", "q2d_dot_rad_per_s", "status_q2_rad",
            "status_tau_nm", "status_tau_m_nm", "status_state", "status_flags"))
        self._row: dict | None = None
        self._err_max = np.zeros(p.N_AXES)
        self._next_progress_ns = 0
        self._bus_time_s = 0.0        # robot-bus time of the frames of the closed cycles
        # SYNC send times of the last 100 s at 1 kHz (bounded: --hold runs for ever)
        self._cycle_wall_ns: collections.deque[int] = collections.deque(maxlen=100_000)
        self.foreign_master_frames = 0
        self.emcy_dropped = 0
        self._left_operational = np.zeros(p.N_AXES, dtype=int)
        self._heard_at_ns: dict[int, int] = {}
        self._last_good_q2d: list | None = None     # of the last COMMAND that could be sent

    # --- wiring ----------------------------------------------------------------------
    def subscriptions(self):
        return {"robot": None}     # every robot-bus frame: it counts what it cannot decode

    def start(self, now_ns: int) -> None:
        super().start(now_ns)
        self._phase_started_ns = now_ns

    def next_deadline_ns(self):
        deadlines = [super().next_deadline_ns()]
        c = self.config
        if self.phase in ("boot", "configure"):
            deadlines.append(self._phase_started_ns + int(c.startup_timeout_s * 1e9))
        elif self.phase in ("run", "hold"):
            if c.pacing == "realtime":
                deadlines.append(self._next_sync_ns)
            else:
                deadlines.append(self._cycle_sent_ns + int(c.timeout_s * 1e9))
        return min(d for d in deadlines if d is not None)

    def current_cycle(self) -> int | None:
        return self.cycle if self.phase in ("run", "hold") else None

    def frames_wait_for_deadline(self) -> bool:
        # real time: a cycle's STATUS are judged at its deadline, the next SYNC; reading
        # them then (each stamped with its arrival) spares a wake per frame, and the
        # highest-priority node no longer preempts the joints that are still answering
        return self.config.pacing == "realtime" and self.phase in ("run", "hold")

    # --- phases ----------------------------------------------------------------------
    def on_timer(self, now_ns: int) -> None:
        super().on_timer(now_ns)
        c = self.config
        if self.phase in ("boot", "configure"):
            if now_ns - self._phase_started_ns > c.startup_timeout_s * 1e9:
                missing = self._missing_nodes() if self.phase == "boot" else \
                    [node_name(n) for n, q in self._sdo_queue.items() if q]
                what = "heartbeat" if self.phase == "boot" else "SDO answer"
                self._config_error(f"no {what} within {c.startup_timeout_s} s from "
                                   f"{', '.join(missing)}")
        elif self.phase in ("run", "hold"):
            if c.pacing == "realtime":
                if now_ns >= self._next_sync_ns:
                    self._close_cycle(now_ns)
                    period_ns = int(c.period_s * 1e9)
                    self._next_sync_ns += period_ns
                    if now_ns > self._next_sync_ns:   # behind by whole cycles: skip them, count
                        lost = (now_ns - self._next_sync_ns) // period_ns + 1
                        self.counters.missed_cycles += int(lost)
                        self._next_sync_ns += int(lost) * period_ns
                    if not self.done:
                        self._send_cycle(now_ns)
            elif now_ns - self._cycle_sent_ns > c.timeout_s * 1e9:
                missing = sorted(self._expected - set(self.status))
                self._expected -= set(missing)
                self._fault(f"{self._who_is_silent(missing, now_ns)} "
                            f"(no STATUS({self.cycle}) within {c.timeout_s} s)", now_ns, missing)
                self._close_cycle(now_ns)
                if not self.done:
                    self._send_cycle(now_ns)

    def _missing_nodes(self) -> list[str]:
        need = set(p.JOINT_NODE_IDS) | ({p.PLANT_NODE_ID} if self.config.expect_plant else set())
        return [node_name(n) for n in sorted(need - self.heard)]

    def _config_error(self, message: str) -> None:
        self.failure = message
        self.exit_code = EXIT_CONFIG
        self.send("robot", p.NMT_ID, p.encode_nmt(p.NmtCommand.STOP))
        self.phase = "stopped"
        self.done = True

    def _begin_configure(self, now_ns: int) -> None:
        self.phase = "configure"
        self._phase_started_ns = now_ns
        self._sdo_queue = {a: list(self.setups[a - 1].sdo_writes()) for a in p.JOINT_NODE_IDS}
        for a in p.JOINT_NODE_IDS:
            self._send_next_sdo(a, now_ns)

    def _send_next_sdo(self, node: int, now_ns: int) -> None:
        queue = self._sdo_queue[node]
        if queue and self.phase in ("run", "hold"):
            # while cycling, SDO requests go out just before SYNC (one step per joint and
            # cycle) so a gain change lands on the same cycle in every run (lockstep)
            self._sdo_ready.add(node)
            return
        if queue:
            obj, value = queue[0]
            self.send("robot", p.SDO_REQUEST_BASE + node, p.encode_sdo_download(obj, value))
        elif self.phase == "configure" and not any(self._sdo_queue.values()):
            self._begin_run(now_ns)

    def _begin_run(self, now_ns: int) -> None:
        self.send("robot", p.NMT_ID, p.encode_nmt(p.NmtCommand.START))
        self.nmt_state = p.NmtState.OPERATIONAL
        self.phase = "run"
        self._expected = set(p.JOINT_NODE_IDS)
        self._t0_ns = now_ns
        self._bus_time_s = 0.0      # the load is of the cyclic phase, not of start-up SDO
        self._next_sync_ns = now_ns + int(self.config.period_s * 1e9)   # cycle 0 goes now
        self._next_progress_ns = now_ns
        self._send_cycle(now_ns)

    def _send_cycle(self, now_ns: int) -> None:
        c = self.config
        k = self.cycle + 1
        if self.phase == "run" and c.n_cycles is not None and k >= c.n_cycles:
            self._finish(now_ns)
            return
        if self.phase == "hold" and k >= self._hold_until_cycle:
            self._finish(now_ns)
            return
        self.cycle = k
        # the two cycles' dicts change places: no new dict per cycle
        previous, self._previous_status = self._previous_status, self.status
        previous.clear()
        self.status = previous
        self._untrusted.clear()
        while (self.phase == "run" and self._gain_changes
               and self._gain_changes[0][0] <= k * c.period_s + 1e-12):
            _, axis, gains = self._gain_changes.pop(0)
            self.request_gains(axis, gains, now_ns)
        if self.phase == "run":
            for up in self._scheduled.due(k):
                self.request_gains(up.axis + 1, up.gains, now_ns, up.inertia_interval_kgm2,
                                   planned_cycle=up.apply_cycle)
        while (self.phase == "run" and self._commands
               and self._commands[0].at_s <= k * c.period_s + 1e-12):
            self._timeline_command(self._commands.pop(0))
        for axis in sorted(self._sdo_ready):
            obj, value = self._sdo_queue[axis][0]
            self.send("robot", p.SDO_REQUEST_BASE + axis, p.encode_sdo_download(obj, value))
        self._sdo_ready.clear()
        if self.phase == "run" and self._mode == p.CommandMode.TRACK:
            mode = p.CommandMode.TRACK
            self._q2d, torque, velocity = self.central.setpoint(self.trajectory, k * c.period_s,
                                                                c.feedforward)
            g, v = torque.tolist(), velocity.tolist()
        else:                       # holding: the set-points stay where they were
            mode = p.CommandMode.HOLD
            g, v = self.central.gravity_nm(self._q2d).tolist(), None
        q2d = self._q2d.tolist()
        try:
            data = p.encode_command(k, mode, (1 << p.N_AXES) - 1, q2d, g, v)
            self._last_good_q2d = q2d
        except p.ProtocolError as exc:
            # never send what cannot be sent right: hold the last set-point that could
            self._fault(f"cycle {k}: the set-point cannot be sent ({exc})", now_ns, [])
            if self._last_good_q2d is None:
                self._config_error(f"cycle {k}: the first set-point cannot be sent ({exc})")
                return
            q2d = self._last_good_q2d
            self._q2d[:] = q2d
            g = self.central.gravity_nm(self._q2d).tolist()     # holding: gravity alone
            data = p.encode_command(k, p.CommandMode.HOLD, (1 << p.N_AXES) - 1, q2d, g)
        self.send("robot", p.SYNC_ID, p.encode_sync(k), fd=True)
        self.send("robot", p.COMMAND_ID, data, fd=True)
        self._account(p.SYNC_LENGTH, True)
        self._account(p.COMMAND_LENGTH, True)
        q2d_wire, g_wire, v_wire = p.command_setpoints(data)
        self._q2d_wire[:] = q2d_wire
        self._cycle_sent_ns = now_ns
        self._cycle_wall_ns.append(now_ns)
        if self.record:
            self._row = {"cycle": k, "q2d_rad": list(q2d_wire), "gravity_nm": list(g_wire),
                         "q2d_dot_rad_per_s": list(v_wire)}

    def _timeline_command(self, command) -> None:
        """A mode change (every joint) or an NMT command (one joint) the scenario asks for
        at this cycle; what the joint then does is expected, not a fault."""
        if command.mode is not None:
            self._mode = p.CommandMode.HOLD if command.mode == "hold" else p.CommandMode.TRACK
            self._hold_commanded |= self._mode == p.CommandMode.HOLD
            return
        nmt = {"start": p.NmtCommand.START, "stop": p.NmtCommand.STOP,
               "pre_operational": p.NmtCommand.PRE_OPERATIONAL}[command.nmt]
        self.send("robot", p.NMT_ID, p.encode_nmt(nmt, command.axis))
        self._nmt_released.add(command.axis)
        if nmt == p.NmtCommand.STOP:
            self._expected.discard(command.axis)       # a stopped joint sends no STATUS
        else:
            self._expected.add(command.axis)

    def _account(self, length: int, fd: bool) -> None:
        if self.bus_time_of is not None:
            self._bus_time_s += self.bus_time_of(length, fd)

    def _close_cycle(self, now_ns: int) -> None:
        """Cycle `self.cycle` ends: every STATUS in (lockstep) or its deadline (real time)."""
        missing = [a for a in self._expected if a not in self.status]
        self.counters.cycles += 1
        self.window.record(not missing)
        if missing:
            self.counters.missed_cycles += 1
        for a in p.JOINT_NODE_IDS:
            self._missing_in_a_row[a - 1] = self._missing_in_a_row[a - 1] + 1 if a in missing else 0
            self._arming.kept(a - 1, a not in missing)
        nan = math.nan
        self.record_cycle((self.cycle, now_ns, self.phase, sum(1 << (a - 1) for a in missing),
                           *self._q2d_wire.tolist(),
                           *(self.status[a].q2_rad if a in self.status else nan
                             for a in p.JOINT_NODE_IDS),
                           *(int(self.status[a].state) if a in self.status else -1
                             for a in p.JOINT_NODE_IDS)))
        if self._row is not None:
            nan = math.nan
            row = self._row
            for key, attr in (("status_q2_rad", "q2_rad"), ("status_tau_nm", "tau_nm"),
                              ("status_tau_m_nm", "tau_m_nm"), ("status_state", "state"),
                              ("status_flags", "flags")):
                row[key] = [float(getattr(self.status[a], attr)) if a in self.status else nan
                            for a in p.JOINT_NODE_IDS]
            self.trace.append(tuple(row[key] for key in self.trace.columns))
            self._row = None
        if self.progress is not None and now_ns >= self._next_progress_ns:
            self.progress(self.progress_report(now_ns))
            self._err_max[:] = 0
            self._next_progress_ns = now_ns + int(self.config.progress_interval_s * 1e9)
        if self.phase == "run":
            silent = [a for a in p.JOINT_NODE_IDS
                      if self._missing_in_a_row[a - 1] >= self.config.missing_cycles_to_fault
                      and self._arming.armed(a - 1, self.cycle)]
            if silent:
                self._expected -= set(silent)
                self._fault(f"{self._who_is_silent(silent, now_ns)} "
                            f"({self.config.missing_cycles_to_fault} cycles without STATUS)",
                            now_ns, silent)
            else:
                for a, s in self.status.items():
                    if a in self._untrusted:
                        continue           # two STATUS disagreed: this cycle says nothing
                    if a in self._nmt_released:
                        if s.state == p.JointState.OPERATIONAL:
                            self._nmt_released.discard(a)      # back, after an NMT START
                        continue
                    if s.state == p.JointState.OPERATIONAL or (
                            self._hold_commanded and s.state == p.JointState.HOLD):
                        self._seen_operational.add(a)
                        self._left_operational[a - 1] = 0
                    elif a in self._seen_operational or self.cycle >= 100:
                        # a joint that has not tracked yet (real time: COMMAND(0) came after
                        # its grace) is still starting; only one that was OPERATIONAL leaves
                        self._left_operational[a - 1] += 1
                left = [(a, self.status[a].state) for a in sorted(self.status)
                        if self._left_operational[a - 1] >= LEFT_OPERATIONAL_CYCLES]
                if left:
                    a, state = left[0]
                    self._fault(f"{node_name(a)} left OPERATIONAL: {state.name}"
                                f"{self._cause_from_emcy(a)}", now_ns, [])

    def _who_is_silent(self, silent: Sequence[int], now_ns: int) -> str:
        """Blame the node that failed: when no joint answers, their common source of
        sensors is the first suspect (the plant); its heartbeat tells."""
        joints = ", ".join(node_name(a) for a in silent)
        if set(silent) != set(p.JOINT_NODE_IDS) or not self.config.expect_plant:
            return f"{joints} stopped answering"
        heard = self._heard_at_ns.get(p.PLANT_NODE_ID)
        quiet_s = (now_ns - heard) / 1e9 if heard is not None else math.inf
        if quiet_s > 3 * DEFAULT_HEARTBEAT_PERIOD_S:   # CiA 301 consumer: 3 periods
            return (f"plant stopped: no joint answered and its heartbeat is silent for "
                    f"{quiet_s:.2f} s")
        return (f"no joint answered: the plant, the plant bus or its SENSORS are gone "
                f"(the plant's heartbeat was last heard {quiet_s:.2f} s ago)")

    def _cause_from_emcy(self, axis: int) -> str:
        for e in reversed(self.emcy_received):
            if e["node"] == node_name(axis):
                return f" ({e['text']})"
        return ""

    @property
    def bus_load(self) -> float:
        """Robot-bus time per cycle over the period, since the run began (0 before)."""
        cycles = self.counters.cycles
        return self._bus_time_s / (cycles * self.config.period_s) if cycles else 0.0

    def progress_report(self, now_ns: int) -> dict:
        return {"type": "progress", "cycle": self.cycle, "n_cycles": self.config.n_cycles,
                "t_s": self.cycle * self.config.period_s, "phase": self.phase,
                "wall_s": (now_ns - self._t0_ns) / 1e9,
                "tracking_error_max_rad": self._err_max.tolist(),
                "bus_load": self.bus_load, "late": self.counters.late_frames,
                "missed": self.counters.missed_cycles, "rejected": self.counters.rejected_frames,
                "success_rate": self.window.success_rate}

    def _fault(self, message: str, now_ns: int, silent_axes: Sequence[int]) -> None:
        """Everybody HOLDs for hold_after_fault_s, then NMT STOP; exit EXIT_FAULT."""
        if self.phase != "run":
            return
        self.fault(message, now_ns)
        self.failure = message
        self.exit_code = EXIT_FAULT
        self.phase = "hold"
        self._hold_until_cycle = self.cycle + 1 + max(1, round(self.config.hold_after_fault_s /
                                                               self.config.period_s))
        self.emcy(p.EmcyCode.COMMUNICATION_TIMEOUT if silent_axes else p.EmcyCode.SOFTWARE_INTERNAL,
                  0, self.cycle, silent_axes[0] if silent_axes else 0, now_ns)
        if self.progress is not None:
            self.progress({"type": "fault", "cycle": self.cycle, "message": message})

    def _finish(self, now_ns: int) -> None:
        self.send("robot", p.NMT_ID, p.encode_nmt(p.NmtCommand.STOP))
        self.nmt_state = p.NmtState.STOPPED
        self.phase = "stopped"
        if self.progress is not None:
            self.progress(self.progress_report(now_ns))
        self.done = True

    def stop(self, reason: str) -> None:
        if self.failure is None and self.phase != "stopped":
            self.failure = f"stopped: {reason}"
            self.exit_code = EXIT_FAULT if self.phase in ("run", "hold") else self.exit_code
        self._finish(time.monotonic_ns())

    # --- frames ----------------------------------------------------------------------
    def on_frame(self, role: str, arbitration_id: int, data: bytes, now_ns: int) -> None:
        try:
            kind = p.classify(arbitration_id)
        except p.UnknownFrameError:
            self.counters.reject("unknown COB-ID")
            return
        name = kind.name
        # bus load per cycle: what the cycle carries; heartbeats come per wall-clock time
        # (10 Hz, ~0.5 % of the bus in real time) and would inflate a slow lockstep run.
        # (The runner keeps this node's own frames, which udp_multicast loops back, away.)
        if name != "HEARTBEAT":
            self._account(len(data), kind.fd)
        try:
            if name == "STATUS":
                self._on_status(kind.node_id, p.decode_status(data), now_ns)
            elif name == "HEARTBEAT":
                p.decode_heartbeat(data)
                self.heard.add(kind.node_id)
                self._heard_at_ns[kind.node_id] = now_ns
                if self.phase == "boot" and not self._missing_nodes():
                    self._begin_configure(now_ns)
            elif name == "SDO_RESPONSE":
                self._on_sdo_response(kind.node_id, p.decode_sdo(data), now_ns)
            elif name == "EMCY":
                self._on_emcy(kind.node_id, p.decode_emcy(data), now_ns)
            elif name in ("SYNC", "COMMAND", "NMT", "SDO_REQUEST"):
                self.foreign_master_frames += 1
                self.counters.reject(f"{name} from another master")
                self.emcy(p.EmcyCode.FRAME_CONFLICT, 0, max(self.cycle, 0), arbitration_id,
                          now_ns)
            else:
                self.counters.reject(f"{name} on the robot bus")
        except p.ProtocolError as exc:
            self.reject_malformed(name, exc)

    def _on_status(self, axis: int, status: p.Status, now_ns: int) -> None:
        if self.phase not in ("run", "hold"):
            return
        if status.cycle16 != p.cycle16(self.cycle):
            d = p.cycle_delta(status.cycle16, self.cycle)
            previous = self._previous_status.get(axis)
            if d == -1 and previous is not None and status != previous:
                # a second, different STATUS of the cycle just closed (in lockstep the
                # first may have closed it): a second sender; what it said does not count
                self._status_conflict(axis, now_ns)
                self._left_operational[axis - 1] = 0
                return
            self.counters.late_frames += 1
            self.counters.reject("STATUS stale" if d < 0 else "STATUS from the future")
            return
        if axis in self.status:
            if status == self.status[axis]:
                self.counters.reject("STATUS duplicate")
            else:
                self._status_conflict(axis, now_ns)
                self._untrusted.add(axis)
            return
        self.status[axis] = status
        if self._expected <= self.status.keys():     # the cycle's last STATUS: its latency
            self.cycle_latency_us.append(round((now_ns - self._cycle_sent_ns) / 1e3, 1))
        e = abs(self._q2d_wire[axis - 1] - status.q2_rad)
        if e > self._err_max[axis - 1]:
            self._err_max[axis - 1] = e
        if self.config.pacing == "lockstep" and self._expected <= self.status.keys():
            self._close_cycle(now_ns)
            if not self.done:
                self._send_cycle(now_ns)

    def _status_conflict(self, axis: int, now_ns: int) -> None:
        self.counters.reject("STATUS conflict")
        self.emcy(p.EmcyCode.FRAME_CONFLICT, 0, self.cycle, p.STATUS_BASE + axis, now_ns)

    def request_gains(self, axis: int, gains: JointGains, now_ns: int,
                      inertia_interval_kgm2: tuple[float, float] | None = None, *,
                      planned_cycle: int | None = None) -> None:
        """Upload new gains to joint ``axis`` while running (on request, or scheduled:
        then for ``inertia_interval_kgm2``, to run from ``planned_cycle``).

        Staged over SDO and applied by the joint at its commit, atomically, or
        refused (stability conditions) while it keeps its gains; the outcome goes
        to ``gain_requests`` and the report.  Cycles go on meanwhile.
        """
        queue = self._sdo_queue.setdefault(axis, [])
        idle = not queue
        queue.extend(gain_upload_writes(gains, inertia_interval_kgm2))
        request = {"axis": axis, "gains": vars(wire_gains(gains)).copy(),
                   "requested_cycle": self.cycle, "result": None}
        if planned_cycle is not None:
            request.update(planned_cycle=planned_cycle,
                           inertia_interval_kgm2=list(inertia_interval_kgm2))
        self.gain_requests.append(request)
        if idle:
            self._send_next_sdo(axis, now_ns)

    def _gain_request_done(self, axis: int, result: str) -> None:
        for r in self.gain_requests:
            if r["axis"] == axis and r["result"] is None:
                r["result"] = result
                r["done_cycle"] = self.cycle
                return

    def _on_sdo_response(self, node: int, frame: p.SdoFrame, now_ns: int) -> None:
        queue = self._sdo_queue.get(node)
        if not queue:
            self.counters.reject("SDO response without a request")
            return
        obj, value = queue[0]
        if (frame.index, frame.subindex) != (obj.index, obj.subindex):
            self.counters.reject("SDO response for another object")
            return
        if frame.is_abort and self._sdo_retried.get(node) != (obj.index, obj.subindex):
            # anyone can send an abort on this COB-ID: ask once more before believing it
            self._sdo_retried[node] = (obj.index, obj.subindex)
            self.counters.reject("SDO abort, asked again")
            if self.phase in ("run", "hold"):
                self._sdo_ready.add(node)
            else:
                self.send("robot", p.SDO_REQUEST_BASE + node, p.encode_sdo_download(obj, value))
            return
        self._sdo_retried.pop(node, None)
        if frame.is_abort:
            why = [e for e in self.emcy_received if e["node"] == node_name(node)]
            extra = f"; its EMCY: {why[-1]['text']}" if why else ""
            message = (f"{node_name(node)} refused {obj.name} = {value}: "
                       f"{p.abort_name(frame.abort_code)} (0x{frame.abort_code:08x}){extra}")
            if self.phase in ("run", "hold"):
                # a request while running: drop the rest of it; the joint kept its gains
                while queue and queue[0][0].name != "commit_gains":
                    queue.pop(0)
                if queue:
                    queue.pop(0)
                self._gain_request_done(node, "refused: " + message)
                self._send_next_sdo(node, now_ns)
                return
            self._config_error(message)
            return
        queue.pop(0)
        if obj.name == "commit_gains" and self.phase in ("run", "hold"):
            self._gain_request_done(node, "applied")
        self._send_next_sdo(node, now_ns)

    def _on_emcy(self, node: int, e: p.Emergency, now_ns: int) -> None:
        text = f"{e.code.name} detail {e.detail}"
        if e.code == p.EmcyCode.PARAMETER_REFUSED and e.detail in (24, 27, 36):
            text = f"gains break condition ({e.detail})"
        elif e.code == p.EmcyCode.PARAMETER_REFUSED and e.detail == 1:
            text = "gains make the sampled loop unstable"
        elif e.code == p.EmcyCode.COMMUNICATION_TIMEOUT:
            text = f"{node_name(e.detail)} fell silent"
        if len(self.emcy_received) >= EMCY_LOG_LENGTH:
            self.emcy_dropped += 1
            return
        self.emcy_received.append({"node": node_name(node), "code": f"0x{int(e.code):04x}",
                                   "text": text, "cycle": self.cycle})

    def report(self) -> dict:
        r = super().report()
        walls = np.diff(np.array(self._cycle_wall_ns, dtype=np.int64)) / 1e3
        r.update(cycles_sent=self.cycle + 1 if self.cycle >= 0 else 0, phase=self.phase,
                 gain_requests=self.gain_requests,
                 emcy_received=self.emcy_received, emcy_dropped=self.emcy_dropped,
                 foreign_master_frames=self.foreign_master_frames,
                 bus_load=self.bus_load,
                 cycle_wall_us_median=float(np.median(walls)) if walls.size else None,
                 cycle_latency_us=self.cycle_latency_us)
        return r
