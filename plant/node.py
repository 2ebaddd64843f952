"""The plant node: answers SYNC(k) with SENSORS(k), integrates on MOTOR_TORQUE(k).

Cycle k: on SYNC(k) the plant samples every joint's
sensors at t_k and sends SENSORS(k) on the plant bus; when MOTOR_TORQUE(k) of
every live axis has arrived it integrates [t_k, t_k + T] (zero-order hold).
A SYNC(k+1) that comes before cycle k is integrated waits (lockstep) or
integrates at once with the missing axes' last torque held (real time).

Safe state: an axis whose joint asks for it (MOTOR_TORQUE control BRAKE) or
falls silent (lockstep: ``timeout_s``; real time: ``missing_cycles_to_brake``
cycles in a row, counted once it has kept the cycle, ``PeerArming``) gets its
brake engaged: motor locked, tau_m ignored.  If SYNC
falls silent every brake engages and plant time stops (it only advances with
SYNC).  NMT STOP (or a stop from outside) engages every brake until NMT START.

Physical limits: a motor cannot deliver more than its drive's peak torque,
so a larger tau_m is saturated there (counted, EMCY 0x8311 with the axis).
Plant time cannot leap: a SYNC is accepted only one cycle ahead in lockstep,
and in real time at most as many cycles ahead as the wall clock has advanced
(the gap is integrated with the torques held); after SYNC was lost the next
one restarts the count without integrating the gap.  The plant never imports
a controller.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.dynamics import FlexibleJointPlant
from robot_bus import protocol as p
from robot_bus.frames import CYCLE_PERIOD_S
from robot_bus.node import (DEFAULT_HEARTBEAT_PERIOD_S, MISSING_CYCLES_TO_FAULT, Node,
                            PeerArming, Trace)


# real time: a SYNC may lead the cycle the clock started at by the clock's run, plus this
# much relative drift between the master's clock and the plant's
SYNC_CLOCK_DRIFT = 1e-4
# refused SYNCs that keep coming one cycle apart this often: the plant re-learns the cycle
RESYNC_SYNC_FRAMES = 3


@dataclass(frozen=True)
class PlantNodeConfig:
    period_s: float = CYCLE_PERIOD_S
    pacing: str = "lockstep"
    timeout_s: float = 0.25
    missing_cycles_to_brake: int = MISSING_CYCLES_TO_FAULT
    # real time: the joints' MOTOR_TORQUE wait this long after SENSORS went out and are
    # then read together (later ones one by one, until the next SYNC): woken by each, the
    # plant preempted a joint still answering seven times a cycle; 0.5 ms after SENSORS
    # leaves its integration (~0.1 ms) well inside the cycle
    torque_gather_s: float = 0.5e-3
    heartbeat_period_s: float = DEFAULT_HEARTBEAT_PERIOD_S
    exit_on_stop: bool = True

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


class PlantNode(Node):
    name = "plant"
    node_id = p.PLANT_NODE_ID
    fault_record_columns = ("cycle", "t_ns", "brakes_mask", "missing_mask",
                            *(f"tau_m_{a}_nm" for a in p.JOINT_NODE_IDS),
                            *(f"q1_{a}_rad" for a in p.JOINT_NODE_IDS),
                            *(f"q2_{a}_rad" for a in p.JOINT_NODE_IDS))

    def __init__(self, plant: FlexibleJointPlant, config: PlantNodeConfig = PlantNodeConfig(),
                 record: bool = False):
        super().__init__(heartbeat_period_s=config.heartbeat_period_s)
        if plant.n_joints != p.N_AXES:
            raise p.RobotBusError(f"the bus protocol carries {p.N_AXES} axes; the plant has "
                                  f"{plant.n_joints}")
        self.plant = plant
        self.config = config
        n = p.N_AXES
        self.cycle: int | None = None          # cycle of the last SENSORS sent
        self.integrated = True                 # cycle `cycle` integrated
        self._torque = [None] * n              # MotorTorque of this cycle per axis
        self._early = [None] * n               # MotorTorque of the next cycle, come early
        self._before_step: tuple | None = None  # (plant snapshot, tau, torques) of the step
        self._held_before_step = np.zeros(n)   # each motor's torque of the cycle before
        self.tau_m_held = np.zeros(n)
        self.dead = [False] * n    # axes that fell silent (lists: read every cycle, no numpy)
        self.brakes = np.zeros(n, dtype=bool)
        self._missing_in_a_row = [0] * n
        self._arming = PeerArming(n)
        self._pending_sync: int | None = None
        self._sensors_sent_ns = 0
        self._torques_gathered = True          # no MOTOR_TORQUE waits (real time, gathering)
        self._torque_gather_ns = int(config.torque_gather_s * 1e9)
        self._last_sync_ns: int | None = None
        self._tau_buffer = np.zeros(n)
        self.sync_lost = False
        self.stopped = False                   # NMT STOP: every brake until NMT START
        self._stop_pending = False             # NMT STOP once the open cycle is integrated
        self._sync_anchor = (0, 0)             # (cycle, time): where real-time SYNC started
        self._refused_syncs: tuple[int, int] | None = None   # (cycle, count) refused in a row
        self._sync_restart = False             # NMT START: the next SYNC starts the count
        self.peak_torque_nm = np.array([d.motor_torque_limit_nm for d in plant.model.drives])
        self.last_tau_applied_nm = np.zeros(n)
        self.saturated_cycles = np.zeros(n, dtype=int)
        self._period_ns = int(round(config.period_s * 1e9))
        self.record = record
        self.trace = Trace((
            "cycle", "q1_meas_rad", "q2_meas_rad", "tau_meas_nm", "tau_m_nm", "brakes",
            "q1_rad", "q2_rad", "q1_dot_rad_per_s", "q2_dot_rad_per_s"))
        self._row: dict | None = None

    def subscriptions(self):
        return {"robot": [p.NMT_ID, p.SYNC_ID],
                "plant": [p.MOTOR_TORQUE_BASE + a for a in p.JOINT_NODE_IDS]}

    # --- timers ----------------------------------------------------------------------
    def frames_wait_for_deadline(self) -> bool:
        return not (self._torques_gathered or self.integrated)   # PlantNodeConfig.torque_gather_s

    def next_deadline_ns(self):
        deadlines = [super().next_deadline_ns()]
        if not self._torques_gathered:
            deadlines.append(self._sensors_sent_ns + self._torque_gather_ns)
        if not self.integrated and self.config.pacing == "lockstep":
            deadlines.append(self._sensors_sent_ns + self._torque_timeout_ns())
        if self._last_sync_ns is not None and not self.sync_lost:
            deadlines.append(self._last_sync_ns + self._sync_timeout_ns())
        return min(d for d in deadlines if d is not None)

    def current_cycle(self) -> int | None:
        return self.cycle

    def _torque_timeout_ns(self) -> int:
        # lockstep: a joint waits half the timeout for a COMMAND that may never come,
        # then answers late; a joint that does not answer within it is gone
        return int(self.config.timeout_s * 1e9)

    def _sync_timeout_ns(self) -> int:
        # lockstep: the master, diagnosing first, may take a whole timeout per cycle
        factor = 2 if self.config.pacing == "lockstep" else 1
        return factor * int(self.config.timeout_s * 1e9)

    def on_timer(self, now_ns: int) -> None:
        super().on_timer(now_ns)
        if not self._torques_gathered and now_ns >= self._sensors_sent_ns + self._torque_gather_ns:
            self._torques_gathered = True
        if (not self.integrated and self.config.pacing == "lockstep"
                and now_ns >= self._sensors_sent_ns + self._torque_timeout_ns()):
            for a in range(p.N_AXES):
                if self._torque[a] is None and not self.dead[a]:
                    self._axis_dead(a, now_ns)
            self._integrate(now_ns)
        if (self._last_sync_ns is not None and not self.sync_lost
                and now_ns - self._last_sync_ns > self._sync_timeout_ns()):
            self.sync_lost = True
            self.brakes[:] = True
            self.plant.set_brakes(self.brakes)
            self.emcy(p.EmcyCode.COMMUNICATION_TIMEOUT, 0, self.cycle or 0,
                      p.CONTROLLER_NODE_ID, now_ns)
            self.fault("SYNC (robot controller) fell silent; all brakes engaged", now_ns)

    def _axis_dead(self, a: int, now_ns: int) -> None:
        self.dead[a] = True
        self.brakes[a] = True
        self.emcy(p.EmcyCode.COMMUNICATION_TIMEOUT, 0, self.cycle or 0, a + 1, now_ns)
        self.fault(f"joint-{a + 1} fell silent; its brake is engaged", now_ns)

    def _stop_now(self) -> None:
        self._stop_pending = False
        self._pending_sync = None              # nothing that came before the STOP runs after it
        self._brake_all()
        if self.config.exit_on_stop:
            self.stop("NMT stop")

    def _brake_all(self) -> None:
        self.stopped = True
        self.brakes[:] = True
        self.plant.set_brakes(self.brakes)

    def stop(self, reason: str) -> None:
        self._brake_all()
        self.done = True

    # --- frames ----------------------------------------------------------------------
    def on_frame(self, role: str, arbitration_id: int, data: bytes, now_ns: int) -> None:
        if role == "robot" and arbitration_id == p.SYNC_ID:
            try:
                k = p.decode_sync(data)
            except p.ProtocolError:
                self.counters.reject("SYNC length")
                return
            self._on_sync(k, now_ns)
        elif role == "plant" and p.MOTOR_TORQUE_BASE < arbitration_id <= \
                p.MOTOR_TORQUE_BASE + p.N_AXES:
            self._on_torque(arbitration_id - p.MOTOR_TORQUE_BASE - 1, data, now_ns)
        elif role == "robot" and arbitration_id == p.NMT_ID:
            self._on_nmt(data)
        else:
            self.counters.reject("unexpected COB-ID")

    def _on_nmt(self, data: bytes) -> None:
        command = self.nmt_for_me(data)
        if command == p.NmtCommand.STOP:
            self.nmt_state = p.NmtState.STOPPED
            if self.integrated or self.cycle is None:
                self._stop_now()
            else:     # the torques of the open cycle were sent before the STOP: apply them
                self._stop_pending = True
        elif command == p.NmtCommand.START:
            self.nmt_state = p.NmtState.OPERATIONAL
            self._stop_pending = False
            self._sync_restart = True     # the master starts its cycles: take its next SYNC
            if self.stopped:       # the joints decide about their brakes again
                self.stopped = False
                self.brakes[:] = self.dead

    def _sync_refusal(self, k: int, last: int, now_ns: int) -> str | None:
        """Why SYNC(k) cannot be the master's next (plant time cannot leap)."""
        if k <= last:
            return "SYNC stale"
        if self.config.pacing == "lockstep":
            return None if k == last + 1 else "SYNC jump"
        # real time: no further ahead than the clock has run, both since the last SYNC
        # and since the cycle SYNC started at (so forged SYNCs cannot add up), with half
        # a cycle of jitter and the drift two crystals may have
        half = self._period_ns // 2
        since_last_ns = max(0, now_ns - self._last_sync_ns)
        if k - last > 1 + (since_last_ns + half) // self._period_ns:
            return "SYNC jump"
        k0, t0 = self._sync_anchor
        elapsed_ns = max(0, now_ns - t0) * (1.0 + SYNC_CLOCK_DRIFT)
        if k - k0 > (elapsed_ns + half) // self._period_ns:
            return "SYNC jump"
        return None

    def _on_sync(self, k: int, now_ns: int) -> None:
        last = self._pending_sync if self._pending_sync is not None else self.cycle
        restart = last is None or self.sync_lost or self._sync_restart
        self._sync_restart = False
        if not restart:
            refusal = self._sync_refusal(k, last, now_ns)
            if refusal is not None:
                run = self._refused_syncs
                count = run[1] + 1 if run is not None and run[0] + 1 == k else 1
                self._refused_syncs = (k, count)
                if count < RESYNC_SYNC_FRAMES:
                    self.counters.reject(refusal)
                    self.emcy(p.EmcyCode.FRAME_STALE, 0, last, p.SYNC_ID, now_ns)
                    return
                # SYNCs keep coming one cycle apart and keep being refused: the count
                # (a forged first SYNC) is what is wrong; re-learn it, time does not leap
                self.counters.cycle_relearnt += 1
                restart = True
        self._refused_syncs = None
        if restart:
            self._sync_anchor = (k, now_ns)
            if self.cycle is not None and not self.sync_lost:
                self.sync_lost = True      # the cycles before are not integrated again
        # lockstep, a master past its timeout: a newer SYNC replaces the waiting one and
        # the cycles between are integrated with the torques held
        self._start_cycle(k, now_ns)

    def _start_cycle(self, k: int, now_ns: int) -> None:
        restart = self.sync_lost
        self._last_sync_ns = now_ns
        if restart:      # the master is back: joints decide about their brakes again
            self.sync_lost = False
            if not self.stopped:
                self.brakes[:] = self.dead
            if not self.integrated:          # the cycle cut off by the loss is closed
                self.integrated = True
                self._pending_sync = None
        elif self.cycle is not None:
            d = k - self.cycle
            if not self.integrated:
                if self.config.pacing == "lockstep":
                    self._pending_sync = k
                    return
                self.counters.late_frames += sum(1 for a in range(p.N_AXES)
                                                 if self._torque[a] is None and not self.dead[a])
                self._integrate(now_ns)
            for _ in range(d - 1):   # SYNCs lost or skipped: keep physics going, torque held
                self.counters.missed_cycles += 1
                self.plant.step(self._applied(self.tau_m_held), self.config.period_s)
        self._sample_and_send(k, now_ns)

    def _sample_and_send(self, k: int, now_ns: int) -> None:
        self.cycle = k
        self.integrated = False
        self._torque = [None] * p.N_AXES
        self._before_step = None
        for a, early in enumerate(self._early):
            if early is not None and early.cycle16 == p.cycle16(k):
                self._torque[a] = early
        self._early = [None] * p.N_AXES
        sensors = self.plant.read_sensors()
        held = int(p.SensorStatus.TORQUE_HELD) if any(self._missing_in_a_row) else 0
        braked = int(p.SensorStatus.BRAKE_ENGAGED) | held
        row = None
        if self.record:
            state = self.plant.state
            row = {"cycle": k, "q1_meas_rad": [], "q2_meas_rad": [], "tau_meas_nm": [],
                   "q1_rad": state.q1_rad.tolist(), "q2_rad": state.q2_rad.tolist(),
                   "q1_dot_rad_per_s": state.q1_dot_rad_per_s.tolist(),
                   "q2_dot_rad_per_s": state.q2_dot_rad_per_s.tolist()}
        for a, (brake, q1, q2, tau) in enumerate(zip(self.brakes.tolist(), sensors.q1_rad.tolist(),
                                                    sensors.q2_rad.tolist(),
                                                    sensors.tau_nm.tolist())):
            data = p.encode_sensors(k, braked if brake else held, q1, q2, tau)
            self.send("plant", p.SENSORS_BASE + a + 1, data, fd=True)
            if row is not None:        # what the joints read off the wire
                q1_w, q2_w, tau_w = p.sensors_readings(data)
                row["q1_meas_rad"].append(q1_w)
                row["q2_meas_rad"].append(q2_w)
                row["tau_meas_nm"].append(tau_w)
        self._row = row
        self._sensors_sent_ns = now_ns
        self._torques_gathered = not (self.config.pacing == "realtime" and self._torque_gather_ns)
        if all(self.dead) or self.stopped:    # no torque to wait for: the brakes hold
            self._integrate(now_ns)

    def _on_torque(self, a: int, data: bytes, now_ns: int) -> None:
        try:
            torque = p.decode_motor_torque(data)
        except p.ProtocolError as exc:
            self.reject_malformed("MOTOR_TORQUE", exc)
            return
        if self.stopped:
            return                 # every brake stays engaged until NMT START
        if torque.brake and (self.cycle is None or (
                self.integrated and torque.cycle16 == p.cycle16(self.cycle))):
            # a stopping joint asks for its brake between cycles, stamped with the cycle
            # it last answered: braking is the safe state, obeyed whoever asks
            self.brakes[a] = True
            self.plant.set_brakes(self.brakes)
            return
        if self.cycle is not None and torque.cycle16 == p.cycle16(self.cycle + 1):
            # ahead of its SYNC (a joint that got its SENSORS from elsewhere first): kept
            # for the next cycle, where it then counts like one that came in time
            self._early[a] = torque
            return
        if (self.integrated and self._before_step is not None and self.cycle is not None
                and torque.cycle16 == p.cycle16(self.cycle)):
            self._torque_after_step(a, torque, now_ns)
            return
        if self.cycle is None or torque.cycle16 != p.cycle16(self.cycle) or self.integrated:
            self.counters.late_frames += 1
            self.counters.reject("MOTOR_TORQUE stale")
            return
        if self._torque[a] is not None:
            if torque.brake:           # a joint going to its safe state mid-cycle
                self.brakes[a] = True
                self.plant.set_brakes(self.brakes)
                return
            if torque == self._torque[a]:
                self.counters.reject("MOTOR_TORQUE duplicate")
            else:   # a second sender: trust neither, the motor keeps last cycle's torque
                self.counters.reject("MOTOR_TORQUE conflict")
                self.emcy(p.EmcyCode.FRAME_CONFLICT, 0, self.cycle, p.MOTOR_TORQUE_BASE + a + 1,
                          now_ns)
                self._torque[a] = self._torque[a]._replace(tau_m_raw=p.plant_torque_to_wire(
                    float(self.tau_m_held[a])))
            return
        self._torque[a] = torque
        if self.dead[a]:       # it is back
            self.dead[a] = False
        if None not in self._torque or (True in self.dead and all(
                self._torque[i] is not None or self.dead[i] for i in range(p.N_AXES))):
            self._integrate(now_ns)

    def _integrate(self, now_ns: int) -> None:
        tau = self._tau_buffer
        self._held_before_step[:] = self.tau_m_held
        for a in range(p.N_AXES):
            t = self._torque[a]
            self._arming.kept(a, t is not None)
            if t is None:
                self._missing_in_a_row[a] += 1
                if (self.config.pacing == "realtime" and not self.dead[a]
                        and self._missing_in_a_row[a] >= self.config.missing_cycles_to_brake
                        and self._arming.armed(a, self.counters.cycles)):
                    self._axis_dead(a, now_ns)
                if self.dead[a]:
                    self.brakes[a] = True
                tau[a] = self.tau_m_held[a]
            else:
                self._missing_in_a_row[a] = 0
                self.brakes[a] = t.brake
                tau[a] = 0.0 if t.brake else t.tau_m_nm
                self.tau_m_held[a] = tau[a]
        if self.sync_lost or self.stopped:
            self.brakes[:] = True
        self.plant.set_brakes(self.brakes)
        tau_applied = self._applied(tau, now_ns)
        # a different torque for this cycle may still come (a second sender): keep what
        # integrating it again without the first one needs
        self._before_step = (self.plant.snapshot(), tau.copy(), list(self._torque))
        self.plant.step(tau_applied, self.config.period_s)
        self.integrated = True
        self.counters.cycles += 1
        on_time = None not in self._torque
        self.window.record(on_time)
        if not on_time:
            self.counters.missed_cycles += 1
        q1, q2 = self.plant.positions_rad()
        missing = sum(1 << a for a in range(p.N_AXES) if self._torque[a] is None)
        brakes = sum(1 << a for a in range(p.N_AXES) if self.brakes[a])
        self.record_cycle((self.cycle, now_ns, brakes, missing, *tau_applied.tolist(),
                           *q1.tolist(), *q2.tolist()))
        if self._row is not None:
            row = self._row
            row["tau_m_nm"] = tau_applied.tolist()
            row["brakes"] = self.brakes.astype(int).tolist()
            self.trace.append(tuple(row[key] for key in self.trace.columns))
            self._row = None
        if self._stop_pending:
            self._stop_now()
            return
        if self._pending_sync is not None:
            k, self._pending_sync = self._pending_sync, None
            self._start_cycle(k, now_ns)

    def _torque_after_step(self, a: int, torque: p.MotorTorque, now_ns: int) -> None:
        """MOTOR_TORQUE of axis a for the cycle just integrated: a repetition, or a
        second sender's; then neither is trusted and the period is integrated again
        with that motor on last cycle's torque."""
        snapshot, tau, used = self._before_step
        first = used[a]
        if first is None or first == torque:
            self.counters.reject("MOTOR_TORQUE duplicate" if first == torque
                                 else "MOTOR_TORQUE stale")
            return
        self.counters.reject("MOTOR_TORQUE conflict")
        self.emcy(p.EmcyCode.FRAME_CONFLICT, 0, self.cycle, p.MOTOR_TORQUE_BASE + a + 1, now_ns)
        if first.brake or torque.brake:
            return                   # a brake request stands whoever else speaks
        held = self._held_before_step[a]
        self.plant.restore(snapshot)
        tau = tau.copy()
        tau[a] = held
        self.tau_m_held[a] = held
        tau_applied = self._applied(tau, now_ns)
        self.plant.step(tau_applied, self.config.period_s)
        used[a] = first._replace(tau_m_raw=p.plant_torque_to_wire(float(held)))
        self._before_step = None          # once: a third frame changes nothing more
        if self.history:                  # the record says what was integrated in the end
            cycle, t_ns, brakes, missing = self.history.pop()[:4]
            state = self.plant.state
            self.record_cycle((cycle, t_ns, brakes, missing, *tau_applied.tolist(),
                               *state.q1_rad.tolist(), *state.q2_rad.tolist()))
        if self.record and self.trace.rows:
            self.trace.replace_last("tau_m_nm", tau_applied.tolist())

    def _applied(self, tau_nm: np.ndarray, now_ns: int | None = None) -> np.ndarray:
        """The torque the motors deliver: none on a braked axis, at most the drive's peak."""
        tau = np.where(self.brakes, 0.0, tau_nm)
        over = np.abs(tau) > self.peak_torque_nm
        if over.any():
            tau = np.clip(tau, -self.peak_torque_nm, self.peak_torque_nm)
            self.saturated_cycles += over
            if now_ns is not None:
                self.emcy(p.EmcyCode.TORQUE_SATURATED, 0, self.cycle or 0,
                          int(np.argmax(over)) + 1, now_ns)
        self.last_tau_applied_nm = tau
        return tau

    def report(self) -> dict:
        r = super().report()
        r.update(time_s=self.plant.time_s, brakes=self.brakes.astype(int).tolist(),
                 dead_axes=[int(a) + 1 for a in np.nonzero(self.dead)[0]],
                 torque_saturated_cycles=self.saturated_cycles.tolist())
        return r
