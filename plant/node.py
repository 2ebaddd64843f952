"""The plant node: answers SYNC(k) with SENSORS(k), integrates on MOTOR_TORQUE(k).

Cycle k (DESIGN.md section 3): on SYNC(k) the plant samples every joint's
sensors at t_k and sends SENSORS(k) on the plant bus; when MOTOR_TORQUE(k) of
every live axis has arrived it integrates [t_k, t_k + T] (zero-order hold).
A SYNC(k+1) that comes before cycle k is integrated waits (lockstep) or
integrates at once with the missing axes' last torque held (real time).

Safe state: an axis whose joint asks for it (MOTOR_TORQUE control BRAKE) or
falls silent (lockstep: ``timeout_s``; real time: ``missing_cycles_to_brake``
cycles in a row) gets its brake engaged: motor locked, tau_m ignored.  If SYNC
falls silent every brake engages and plant time stops (it only advances with
SYNC).  The plant never imports a controller.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant.dynamics import FlexibleJointPlant
from robot_bus import protocol as p
from robot_bus.node import Node


@dataclass(frozen=True)
class PlantNodeConfig:
    period_s: float = 1e-3
    pacing: str = "lockstep"
    timeout_s: float = 0.25
    missing_cycles_to_brake: int = 10
    heartbeat_period_s: float = 0.1
    exit_on_stop: bool = True

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


class PlantNode(Node):
    name = "plant"
    node_id = p.PLANT_NODE_ID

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
        self.tau_m_held = np.zeros(n)
        self.dead = np.zeros(n, dtype=bool)    # axes that fell silent
        self.brakes = np.zeros(n, dtype=bool)
        self._missing_in_a_row = np.zeros(n, dtype=int)
        self._pending_sync: int | None = None
        self._sensors_sent_ns = 0
        self._last_sync_ns: int | None = None
        self._tau_buffer = np.zeros(n)
        self.sync_lost = False
        self.record = record
        self.trace: dict[str, list] = {k: [] for k in (
            "cycle", "q1_meas_rad", "q2_meas_rad", "tau_meas_nm", "tau_m_nm", "brakes",
            "q1_rad", "q2_rad", "q1_dot_rad_per_s", "q2_dot_rad_per_s")}
        self._row: dict | None = None

    def subscriptions(self):
        return {"robot": [p.NMT_ID, p.SYNC_ID],
                "plant": [p.MOTOR_TORQUE_BASE + a for a in p.JOINT_NODE_IDS]}

    # --- timers ----------------------------------------------------------------------
    def next_deadline_ns(self):
        deadlines = [super().next_deadline_ns()]
        timeout_ns = int(self.config.timeout_s * 1e9)
        if not self.integrated and self.config.pacing == "lockstep":
            deadlines.append(self._sensors_sent_ns + timeout_ns)
        if self._last_sync_ns is not None and not self.sync_lost:
            deadlines.append(self._last_sync_ns + timeout_ns)
        return min(d for d in deadlines if d is not None)

    def on_timer(self, now_ns: int) -> None:
        super().on_timer(now_ns)
        timeout_ns = int(self.config.timeout_s * 1e9)
        if (not self.integrated and self.config.pacing == "lockstep"
                and now_ns >= self._sensors_sent_ns + timeout_ns):
            for a in range(p.N_AXES):
                if self._torque[a] is None and not self.dead[a]:
                    self._axis_dead(a, now_ns)
            self._integrate(now_ns)
        if (self._last_sync_ns is not None and not self.sync_lost
                and now_ns - self._last_sync_ns > timeout_ns):
            self.sync_lost = True
            self.brakes[:] = True
            self.plant.set_brakes(self.brakes)
            self.failure = "SYNC (robot controller) fell silent; all brakes engaged"
            self.emcy(p.EmcyCode.COMMUNICATION_TIMEOUT, 0, self.cycle or 0,
                      p.CONTROLLER_NODE_ID, now_ns)

    def _axis_dead(self, a: int, now_ns: int) -> None:
        self.dead[a] = True
        self.brakes[a] = True
        self.failure = f"joint {a + 1} fell silent; its brake is engaged"
        self.emcy(p.EmcyCode.COMMUNICATION_TIMEOUT, 0, self.cycle or 0, a + 1, now_ns)

    def stop(self, reason: str) -> None:
        self.brakes[:] = True
        self.plant.set_brakes(self.brakes)
        self.done = True

    # --- frames ----------------------------------------------------------------------
    def on_frame(self, role: str, arbitration_id: int, data: bytes, now_ns: int) -> None:
        if arbitration_id == p.SYNC_ID:
            try:
                k = p.decode_sync(data)
            except p.ProtocolError:
                self.counters.reject("SYNC length")
                return
            self._on_sync(k, now_ns)
        elif role == "plant" and (arbitration_id & 0x780) == p.MOTOR_TORQUE_BASE:
            self._on_torque(arbitration_id - p.MOTOR_TORQUE_BASE - 1, data, now_ns)
        elif arbitration_id == p.NMT_ID:
            try:
                command, node = p.decode_nmt(data)
            except p.ProtocolError:
                self.counters.reject("NMT")
                return
            if node in (0, self.node_id):
                if command == p.NmtCommand.STOP:
                    self.nmt_state = p.NmtState.STOPPED
                    if self.config.exit_on_stop:
                        self.stop("NMT stop")
                elif command == p.NmtCommand.START:
                    self.nmt_state = p.NmtState.OPERATIONAL
        else:
            self.counters.reject("unexpected COB-ID")

    def _on_sync(self, k: int, now_ns: int) -> None:
        self._last_sync_ns = now_ns
        if self.sync_lost:      # the master is back: joints decide about their brakes again
            self.sync_lost = False
            self.brakes[:] = self.dead
        if self.cycle is not None:
            d = k - self.cycle
            if d <= 0:
                self.counters.reject("SYNC stale")
                return
            if not self.integrated:
                if self.config.pacing == "lockstep":
                    self._pending_sync = k
                    return
                self.counters.late_frames += sum(1 for a in range(p.N_AXES)
                                                 if self._torque[a] is None and not self.dead[a])
                self._integrate(now_ns)
            for _ in range(d - 1):   # real time: SYNCs lost; keep physics going, torque held
                self.counters.missed_cycles += 1
                self.plant.step(np.where(self.brakes, 0.0, self.tau_m_held), self.config.period_s)
        self._sample_and_send(k, now_ns)

    def _sample_and_send(self, k: int, now_ns: int) -> None:
        self.cycle = k
        self.integrated = False
        self._torque = [None] * p.N_AXES
        sensors = self.plant.read_sensors()
        status = p.SensorStatus.BRAKE_ENGAGED
        held = p.SensorStatus.TORQUE_HELD if np.any(self._missing_in_a_row) else 0
        row = None
        if self.record:
            state = self.plant.state
            row = {"cycle": k, "q1_meas_rad": [], "q2_meas_rad": [], "tau_meas_nm": [],
                   "q1_rad": state.q1_rad.tolist(), "q2_rad": state.q2_rad.tolist(),
                   "q1_dot_rad_per_s": state.q1_dot_rad_per_s.tolist(),
                   "q2_dot_rad_per_s": state.q2_dot_rad_per_s.tolist()}
        for a in range(p.N_AXES):
            s = int(status if self.brakes[a] else 0) | int(held)
            data = p.encode_sensors(k, s, float(sensors.q1_rad[a]), float(sensors.q2_rad[a]),
                                    float(sensors.tau_nm[a]))
            self.send("plant", p.SENSORS_BASE + a + 1, data, fd=True)
            if row is not None:
                wire = p.decode_sensors(data)
                row["q1_meas_rad"].append(wire.q1_rad)
                row["q2_meas_rad"].append(wire.q2_rad)
                row["tau_meas_nm"].append(wire.tau_nm)
        self._row = row
        self._sensors_sent_ns = now_ns
        if self.dead.all():
            self._integrate(now_ns)

    def _on_torque(self, a: int, data: bytes, now_ns: int) -> None:
        try:
            torque = p.decode_motor_torque(data)
        except p.ProtocolError as exc:
            self.reject_malformed("MOTOR_TORQUE", exc)
            return
        if torque.brake and (self.integrated or self.cycle is None):
            self.brakes[a] = True      # a stopping joint asks for its brake between cycles
            self.plant.set_brakes(self.brakes)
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
            self.counters.reject("MOTOR_TORQUE duplicate")
            return
        self._torque[a] = torque
        if self.dead[a]:       # it is back
            self.dead[a] = False
        if all(self._torque[i] is not None or self.dead[i] for i in range(p.N_AXES)):
            self._integrate(now_ns)

    def _integrate(self, now_ns: int) -> None:
        tau = self._tau_buffer
        for a in range(p.N_AXES):
            t = self._torque[a]
            if t is None:
                self._missing_in_a_row[a] += 1
                if (self.config.pacing == "realtime" and not self.dead[a]
                        and self._missing_in_a_row[a] >= self.config.missing_cycles_to_brake):
                    self._axis_dead(a, now_ns)
                if self.dead[a]:
                    self.brakes[a] = True
                tau[a] = self.tau_m_held[a]
            else:
                self._missing_in_a_row[a] = 0
                self.brakes[a] = t.brake
                tau[a] = 0.0 if t.brake else t.tau_m_nm
                self.tau_m_held[a] = tau[a]
        if self.sync_lost:
            self.brakes[:] = True
        self.plant.set_brakes(self.brakes)
        tau_applied = np.where(self.brakes, 0.0, tau)
        self.plant.step(tau_applied, self.config.period_s)
        self.integrated = True
        self.counters.cycles += 1
        on_time = all(self._torque[a] is not None for a in range(p.N_AXES))
        self.window.record(on_time)
        if not on_time:
            self.counters.missed_cycles += 1
        if self._row is not None:
            row = self._row
            row["tau_m_nm"] = tau_applied.tolist()
            row["brakes"] = self.brakes.astype(int).tolist()
            for key in self.trace:
                self.trace[key].append(row[key])
            self._row = None
        if self._pending_sync is not None:
            k, self._pending_sync = self._pending_sync, None
            self._on_sync(k, now_ns)

    def report(self) -> dict:
        r = super().report()
        r.update(time_s=self.plant.time_s, brakes=self.brakes.astype(int).tolist(),
                 dead_axes=[int(a) + 1 for a in np.nonzero(self.dead)[0]])
        return r
