"""One bad frame must not stop, freeze or move the robot.

Each node is driven here by hand, frame by frame, with exactly what a real peer
sends, and then with what a hostile one sends: the probes that once killed,
froze or moved the emulated robot.  The broad random search is
tests/test_fuzz_nodes.py; this file pins the named cases.
"""

import numpy as np
import pytest

from joint_dsp.node import JOINT_STATE_EDGES
from robot_bus import protocol as p
from robot_emu.wiring import Built, RunConfig, build_node

S = p.JointState
NS = 1_000_000      # one 1 ms cycle in ns


@pytest.fixture(scope="module")
def built():
    return Built(RunConfig())


class JointRig:
    """One joint DSP fed like the robot controller and the plant feed it."""

    def __init__(self, built, axis=3):
        self.axis = axis
        self.node = build_node(f"joint-{axis}", built)
        self.node.config = self.node.config.__class__(**{**self.node.config.__dict__,
                                                         "exit_on_stop": False})
        plant = built.plant()
        s = plant.read_sensors()
        self.q1, self.q2, self.tau = (float(x[axis - 1]) for x in (s.q1_rad, s.q2_rad, s.tau_nm))
        self.q2d = list(built.trajectory.sample(0.0))
        self.g = [0.0] * p.N_AXES
        self.t = 0
        self.k = 0
        self.node.start(self.t)
        for obj, value in built.setups()[axis - 1].sdo_writes():
            self.robot(p.SDO_REQUEST_BASE + axis, p.encode_sdo_download(obj, value))
        self.robot(p.NMT_ID, p.encode_nmt(p.NmtCommand.START))

    def robot(self, cob, data):
        self.node.on_frame("robot", cob, data, self.t)

    def plant(self, cob, data):
        self.node.on_frame("plant", cob, data, self.t)

    def command(self, k=None, q2d=None, mode=p.CommandMode.TRACK):
        k = self.k if k is None else k
        return p.encode_command(k, mode, 0x7F, self.q2d if q2d is None else q2d, self.g)

    def sensors(self, k=None, q1=None, q2=None, tau=None):
        k = self.k if k is None else k
        return p.encode_sensors(k, 0, self.q1 if q1 is None else q1,
                                self.q2 if q2 is None else q2, self.tau if tau is None else tau)

    def cycle(self, command=True, **sensors):
        """COMMAND(k) then SENSORS(k), as on the bus; the frames the joint sent."""
        self.node.outbox.clear()
        if command:
            self.robot(p.COMMAND_ID, self.command())
        self.plant(p.SENSORS_BASE + self.axis, self.sensors(**sensors))
        self.node.on_timer(self.t)
        sent = list(self.node.outbox)
        self.k += 1
        self.t += NS
        return sent

    def torques(self, sent):
        return [p.decode_motor_torque(o.data) for o in sent if o.arbitration_id ==
                p.MOTOR_TORQUE_BASE + self.axis]

    def statuses(self, sent):
        return [p.decode_status(o.data) for o in sent if o.arbitration_id ==
                p.STATUS_BASE + self.axis]


def test_the_rig_brings_a_joint_to_operational(built):
    rig = JointRig(built)
    for _ in range(5):
        sent = rig.cycle()
    assert rig.node.state == S.OPERATIONAL
    (status,) = rig.statuses(sent)
    assert status.state == S.OPERATIONAL and status.cycle16 == 4
    assert rig.node.counters.rejected_frames == 0


def test_commands_from_far_ahead_neither_raise_nor_freeze_the_joint(built):
    rig = JointRig(built)
    for _ in range(3):
        rig.cycle()
    for lead in range(1000, 1004):       # a second sender, 1000 cycles ahead
        rig.robot(p.COMMAND_ID, rig.command(rig.k + lead))
    assert rig.node.counters.rejected_by_reason["COMMAND from the future"] == 4
    for _ in range(5):                   # SENSORS before COMMAND, then the usual order
        rig.node.outbox.clear()
        rig.plant(p.SENSORS_BASE + rig.axis, rig.sensors())
        rig.robot(p.COMMAND_ID, rig.command())
        assert [s.cycle16 for s in rig.statuses(rig.node.outbox)] == [rig.k]
        rig.k += 1
        rig.t += NS
    assert rig.node.state == S.OPERATIONAL


def test_a_stop_is_final_until_nmt_start(built):
    rig = JointRig(built)
    for _ in range(3):
        rig.cycle()
    rig.robot(p.COMMAND_ID, rig.command())          # queued before the stop
    rig.node.stop("signal SIGINT")
    assert rig.node.state == S.STOPPED
    for _ in range(5):
        sent = rig.cycle()
        assert rig.node.state == S.STOPPED
        assert all(t.brake and t.tau_m_raw == 0 for t in rig.torques(sent))
        assert rig.statuses(sent) == []                 # no process data while stopped
    rig.robot(p.NMT_ID, p.encode_nmt(p.NmtCommand.START))
    assert rig.node.state == S.PRE_OPERATIONAL          # braked until a TRACK COMMAND
    rig.cycle()
    assert rig.node.state == S.OPERATIONAL


def test_a_set_point_jump_is_refused_and_the_cycle_runs_on_the_held_one(built):
    rig = JointRig(built)
    for _ in range(3):
        rig.cycle()
    held = rig.q2d[rig.axis - 1]
    rig.q2d[rig.axis - 1] = held + 0.1       # in range, but 50 cycles of travel away
    sent = rig.cycle()
    (status,) = rig.statuses(sent)           # answered at once: no stall in lockstep
    assert status.state == S.OPERATIONAL
    assert rig.node.counters.rejected_by_reason["set-point jump"] == 1
    assert (int(p.EmcyCode.SETPOINT_JUMP), rig.axis) in rig.node.emcy_sent
    assert rig.node._held[0] == held
    step = rig.node.config.max_velocity_rad_per_s * rig.node.config.period_s
    rig.q2d[rig.axis - 1] = held + 0.9 * step    # within one cycle's travel: followed
    rig.cycle()
    assert rig.node._held[0] == pytest.approx(held + 0.9 * step, abs=1e-7)


def test_two_different_commands_for_one_cycle_are_both_refused(built):
    rig = JointRig(built)
    for _ in range(3):
        rig.cycle()
    held = rig.node._held[0]
    step = rig.node.config.max_velocity_rad_per_s * rig.node.config.period_s
    forged = list(rig.q2d)
    forged[rig.axis - 1] += 0.5 * step
    rig.robot(p.COMMAND_ID, rig.command(q2d=forged))     # the forger is first
    sent = rig.cycle()                                     # then the master's
    assert rig.node.counters.rejected_by_reason["COMMAND conflict"] == 1
    assert rig.node._held[0] == held and len(rig.statuses(sent)) == 1


def test_implausible_sensors_are_not_a_reading_and_brake_after_three_cycles(built):
    rig = JointRig(built)
    for _ in range(3):
        rig.cycle()
    wire_max = p.POSITION_RANGE_RAD[1]
    sent = rig.cycle(q2=wire_max)
    (torque,) = rig.torques(sent)
    assert torque.tau_m_raw == 0 and rig.node.state == S.OPERATIONAL   # one bad frame: no torque
    rig.cycle()                                                         # a good one resets
    for _ in range(3):
        sent = rig.cycle(q1=3.5)                 # beyond the axis's hard stop (170 deg)
    assert rig.node.state == S.BRAKED
    assert (int(p.EmcyCode.INVALID_SENSOR_INPUT), rig.axis) in rig.node.emcy_sent
    assert all(t.brake and t.tau_m_raw == 0 for t in rig.torques(sent))


def test_sensors_that_leap_ahead_of_the_clock_are_refused(built):
    rig = JointRig(built)
    for _ in range(3):
        rig.cycle()
    rig.plant(p.SENSORS_BASE + rig.axis, rig.sensors(rig.k + 500))
    assert rig.node.counters.rejected_by_reason["SENSORS from the future"] == 1
    sent = rig.cycle()
    assert [s.cycle16 for s in rig.statuses(sent)] == [rig.k - 1]


def test_contradicting_limits_and_writes_while_driven_get_cia301_aborts(built):
    rig = JointRig(built)
    o = p.JOINT_OBJECT_BY_NAME

    def write(name, value):
        rig.node.outbox.clear()
        rig.robot(p.SDO_REQUEST_BASE + rig.axis, p.encode_sdo_download(o[name], value))
        (reply,) = rig.node.outbox
        return p.decode_sdo(reply.data)

    rig.robot(p.NMT_ID, p.encode_nmt(p.NmtCommand.PRE_OPERATIONAL))
    assert not write("position_min_rad", 1.0).is_abort
    answer = write("position_max_rad", -1.0)
    assert answer.is_abort and answer.abort_code == p.SdoAbort.MAX_LESS_THAN_MIN
    rig.robot(p.NMT_ID, p.encode_nmt(p.NmtCommand.START))
    for name, value in (("motor_torque_limit_nm", 10.0), ("position_max_rad", 2.0),
                        ("control_mode", p.CONTROL_MODE_PD)):
        answer = write(name, value)
        assert answer.is_abort and answer.abort_code == p.SdoAbort.DEVICE_STATE, name
    assert not write("kp_nm_per_rad", 1000.0).is_abort       # staging stays open


def test_reading_a_gain_before_any_was_written_is_an_abort_not_a_crash(built):
    node = build_node("joint-2", built)
    node.start(0)
    node.on_frame("robot", p.SDO_REQUEST_BASE + 2,
                  p.encode_sdo_upload_request(p.JOINT_OBJECT_BY_NAME["kp_nm_per_rad"]), 0)
    (reply,) = [o for o in node.outbox if o.arbitration_id == p.SDO_RESPONSE_BASE + 2]
    answer = p.decode_sdo(reply.data)
    assert answer.is_abort and answer.abort_code == p.SdoAbort.NO_DATA


def test_the_joint_blames_the_master_when_commands_and_sensors_stop_together(built):
    rig = JointRig(built)
    for _ in range(3):
        rig.cycle()
    rig.t += 10 * int(rig.node.config.timeout_s * 1e9)     # everything silent
    rig.node.on_timer(rig.t)
    assert rig.node.state == S.HOLD
    assert (int(p.EmcyCode.COMMUNICATION_TIMEOUT), p.CONTROLLER_NODE_ID) in rig.node.emcy_sent
    assert rig.node.fault_record and "robot controller" in rig.node.fault_reason


def test_the_joint_blames_the_plant_when_only_sensors_stop(built):
    rig = JointRig(built)
    for _ in range(3):
        rig.cycle()
    timeout_ns = 2 * int(rig.node.config.timeout_s * 1e9)
    for _ in range(3):
        rig.t += timeout_ns // 2
        rig.robot(p.COMMAND_ID, rig.command())            # the master is alive
        rig.k += 1
        rig.node.on_timer(rig.t)
    assert rig.node.state == S.BRAKED
    assert (int(p.EmcyCode.COMMUNICATION_TIMEOUT), p.PLANT_NODE_ID) in rig.node.emcy_sent


def test_every_state_change_the_rig_sees_is_a_documented_edge(built):
    rig = JointRig(built)
    seen = [rig.node.state]
    for step in [lambda: rig.cycle(), lambda: rig.cycle(),
                 lambda: rig.robot(p.COMMAND_ID, rig.command(mode=p.CommandMode.HOLD)),
                 lambda: rig.cycle(command=False),
                 lambda: rig.robot(p.NMT_ID, p.encode_nmt(p.NmtCommand.PRE_OPERATIONAL)),
                 lambda: rig.robot(p.NMT_ID, p.encode_nmt(p.NmtCommand.START)),
                 lambda: rig.cycle(),
                 lambda: rig.robot(p.NMT_ID, p.encode_nmt(p.NmtCommand.STOP)),
                 lambda: rig.cycle()]:
        step()
        if rig.node.state != seen[-1]:
            assert rig.node.state in JOINT_STATE_EDGES[seen[-1]], (seen, rig.node.state)
            seen.append(rig.node.state)
    assert seen == [S.PRE_OPERATIONAL, S.OPERATIONAL, S.HOLD, S.PRE_OPERATIONAL, S.OPERATIONAL,
                    S.STOPPED]


class PlantRig:
    """The plant node fed like seven joints and the robot controller feed it."""

    def __init__(self, built, pacing="lockstep"):
        self.built = built
        self.node = build_node("plant", built)
        cfg = self.node.config
        self.node.config = cfg.__class__(**{**cfg.to_dict(), "pacing": pacing,
                                            "exit_on_stop": False})
        self.t = 0
        self.k = 0
        self.node.start(0)

    def cycle(self, torques=None, brake=0):
        """SYNC(k), then MOTOR_TORQUE(k) of every axis; the SENSORS it sent."""
        self.node.outbox.clear()
        self.node.on_frame("robot", p.SYNC_ID, p.encode_sync(self.k), self.t)
        sent = [p.decode_sensors(o.data) for o in self.node.outbox
                if o.arbitration_id & 0x780 == p.SENSORS_BASE]
        for a in p.JOINT_NODE_IDS:
            tau = 0.0 if torques is None else torques[a - 1]
            self.node.on_frame("plant", p.MOTOR_TORQUE_BASE + a,
                               p.encode_motor_torque(self.k, 0, brake, tau), self.t)
        self.k += 1
        self.t += NS
        return sent


def test_the_plant_saturates_a_motor_at_its_drives_peak_torque(built):
    rig = PlantRig(built)
    wire_max = p.PLANT_TORQUE_RANGE_NM[1]
    peak = np.array([d.motor_torque_limit_nm for d in built.model.drives])
    for _ in range(10):
        rig.cycle(torques=[wire_max] * 7)
        assert np.all(np.abs(rig.node.last_tau_applied_nm) <= peak)
    np.testing.assert_array_equal(rig.node.last_tau_applied_nm, peak)
    assert rig.node.report()["torque_saturated_cycles"] == [10] * 7
    assert any(code == p.EmcyCode.TORQUE_SATURATED for code, _ in rig.node.emcy_sent)
    q1_dot = rig.node.plant.state.q1_dot_rad_per_s
    assert np.all(np.abs(q1_dot) < 10.0)        # not the 300 rad/s of 32768 N m


@pytest.mark.parametrize("cob", [p.MOTOR_TORQUE_BASE, p.MOTOR_TORQUE_BASE + 8,
                                 p.MOTOR_TORQUE_BASE + 0x7F])
def test_motor_torque_for_no_joint_is_counted_not_indexed(built, cob):
    rig = PlantRig(built)
    rig.cycle()
    rig.node.on_frame("plant", cob, p.encode_motor_torque(1, 0, 0, 1.0), rig.t)
    assert rig.node.counters.rejected_by_reason["unexpected COB-ID"] == 1
    rig.cycle()
    assert rig.node.counters.cycles == 2


@pytest.mark.parametrize("pacing", ["lockstep", "realtime"])
def test_a_sync_that_leaps_ahead_is_refused_and_plant_time_does_not_jump(built, pacing):
    rig = PlantRig(built, pacing)
    for _ in range(3):
        rig.cycle()
    time_s = rig.node.plant.time_s
    rig.node.on_frame("robot", p.SYNC_ID, p.encode_sync(rig.k + 5_000_000), rig.t)
    assert rig.node.counters.rejected_by_reason["SYNC jump"] == 1
    assert rig.node.plant.time_s == time_s
    assert len(rig.cycle()) == 7                    # and the run goes on
    assert rig.node.plant.time_s == pytest.approx(time_s + 1e-3)


def test_real_time_sync_may_skip_the_cycles_the_clock_has_advanced(built):
    rig = PlantRig(built, "realtime")
    rig.cycle()
    rig.t += 3 * NS                          # three SYNCs lost on the bus
    rig.k += 3
    rig.cycle()
    assert rig.node.counters.missed_cycles == 3
    assert rig.node.plant.time_s == pytest.approx(5e-3)


def test_nmt_stop_brakes_every_axis_until_nmt_start(built):
    rig = PlantRig(built)
    rig.cycle(torques=[5.0] * 7)
    rig.node.on_frame("robot", p.NMT_ID, p.encode_nmt(p.NmtCommand.STOP), rig.t)
    for _ in range(3):
        sensors = rig.cycle(torques=[50.0] * 7)
        assert rig.node.brakes.all()
        assert np.all(rig.node.last_tau_applied_nm == 0.0)
        assert all(s.status & p.SensorStatus.BRAKE_ENGAGED for s in sensors)
    rig.node.on_frame("robot", p.NMT_ID, p.encode_nmt(p.NmtCommand.START), rig.t)
    rig.cycle(torques=[5.0] * 7)
    assert not rig.node.brakes.any()


class ControllerRig:
    """The robot controller fed like seven joints and the plant feed it (lockstep)."""

    def __init__(self, built):
        self.node = build_node("robot-controller", built)
        self.t = 0
        self.node.start(0)
        self.sent = []
        for n in (*p.JOINT_NODE_IDS, p.PLANT_NODE_ID):
            self.frame(p.HEARTBEAT_BASE + n, p.encode_heartbeat(p.NmtState.PRE_OPERATIONAL))
        for _ in range(200):                      # answer the start-up SDO writes
            requests = [o for o in self.take() if o.arbitration_id & 0x780 == p.SDO_REQUEST_BASE]
            if not requests:
                break
            for o in requests:
                req = p.decode_sdo(o.data)
                self.frame(p.SDO_RESPONSE_BASE + (o.arbitration_id & 0x7F),
                           p.encode_sdo_download_response(req.index, req.subindex))
        assert self.node.phase == "run"

    def take(self):
        out, self.node.outbox[:] = list(self.node.outbox), []
        self.sent += out
        return out

    def frame(self, cob, data):
        self.node.on_frame("robot", cob, data, self.t)

    def answer(self, state=S.OPERATIONAL, axes=p.JOINT_NODE_IDS):
        """STATUS(k) of the given joints for the cycle the controller is in."""
        k = self.node.cycle
        self.t += NS
        for a in axes:
            self.frame(p.STATUS_BASE + a, p.encode_status(k, state, 0, 0.0, 0.0, 0.0))
        self.node.on_timer(self.t)


def test_a_frame_of_a_length_no_emcy_has_does_not_kill_the_master(built):
    rig = ControllerRig(built)
    rig.answer()
    for length in (9, 12, 16, 47, 48, 64):
        rig.frame(p.EMCY_BASE + 5, bytes(length))
        rig.frame(p.SDO_RESPONSE_BASE + 3, bytes(length))
        rig.frame(p.STATUS_BASE + 2, bytes(length))
    rig.answer()
    assert rig.node.phase == "run" and rig.node.counters.cycles == 2
    assert rig.node.counters.rejected_by_reason["EMCY length"] == 6


def test_a_forged_emcy_or_one_forged_status_does_not_stop_the_robot(built):
    rig = ControllerRig(built)
    for _ in range(3):
        rig.answer()
    rig.frame(p.EMCY_BASE + 3, p.encode_emcy(p.EmcyCode.COMMUNICATION_TIMEOUT, 3, rig.node.cycle,
                                              p.PLANT_NODE_ID))
    rig.answer(S.BRAKED, axes=[4])                   # one forged STATUS of joint 4 first
    rig.answer()
    rig.answer()
    assert rig.node.phase == "run" and rig.node.failure is None
    assert rig.node.emcy_received[-1]["text"] == "plant fell silent"


def test_a_joint_that_really_leaves_operational_is_a_fault_naming_its_cause(built):
    rig = ControllerRig(built)
    for _ in range(3):
        rig.answer()
    rig.frame(p.EMCY_BASE + 4, p.encode_emcy(p.EmcyCode.COMMUNICATION_TIMEOUT, 4, rig.node.cycle,
                                              p.PLANT_NODE_ID))
    for _ in range(2):
        rig.answer(axes=[1, 2, 3, 5, 6, 7])
        rig.answer(S.BRAKED, axes=[4])
    assert rig.node.phase == "hold"
    assert rig.node.failure == "joint-4 left OPERATIONAL: BRAKED (plant fell silent)"
    assert rig.node.fault_record and rig.node.fault_record[-1][0] == rig.node.cycle - 1


def test_no_joint_answering_blames_the_plant_not_the_joints(built):
    rig = ControllerRig(built)
    rig.answer()
    rig.t += 5 * int(rig.node.config.timeout_s * 1e9)     # no STATUS, no plant heartbeat
    rig.node.on_timer(rig.t)
    assert rig.node.failure.startswith("plant stopped: no joint answered"), rig.node.failure


def test_a_command_that_comes_after_its_cycle_ran_late_is_stale_not_a_second_sender(built):
    """SENSORS(k), no COMMAND(k) in time: the cycle runs late on the held set-point.  The
    COMMAND(k) that comes after is late, not another master's: dropped as stale, no EMCY;
    a different COMMAND for a cycle that did run on one stays a conflict."""
    rig = JointRig(built)
    for _ in range(3):
        rig.cycle()
    rig.q2d[rig.axis - 1] += 1e-4                 # the next set-point differs from the last
    rig.node.outbox.clear()
    rig.plant(p.SENSORS_BASE + rig.axis, rig.sensors())
    rig.t += rig.node._command_wait_ns() + 1
    rig.node.on_timer(rig.t)                        # ran late, on the held set-point
    assert [s.cycle16 for s in rig.statuses(rig.node.outbox)] == [rig.k]
    emcy_before = len(rig.node.emcy_sent)
    rig.robot(p.COMMAND_ID, rig.command())          # COMMAND(k), after its cycle
    assert rig.node.counters.rejected_by_reason.get("COMMAND stale") == 1
    assert "COMMAND conflict" not in rig.node.counters.rejected_by_reason
    assert len(rig.node.emcy_sent) == emcy_before
    rig.k += 1
    rig.t += NS
    rig.cycle()                                     # COMMAND(k+1) runs as usual
    rig.q2d[rig.axis - 1] += 1e-4
    rig.robot(p.COMMAND_ID, rig.command(rig.k - 1))  # a different COMMAND(k+1): a second sender
    assert rig.node.counters.rejected_by_reason.get("COMMAND conflict") == 1
    assert rig.node.emcy_sent[-1][0] == p.EmcyCode.FRAME_CONFLICT
    assert rig.node.state == S.OPERATIONAL


def test_the_laws_parameters_are_readable_over_sdo_and_not_writable(built):
    """What a foreign node or tool needs to run the same law: K, T_f, the period and the
    friction compensation, read from the joint as it runs them (against the drive file)."""
    from robot_emu.config import DERIVATIVE_FILTER_S
    axis = 2
    node = build_node(f"joint-{axis}", built)
    node.start(0)
    drive = built.model.drives[axis - 1]
    expected = {"stiffness_nm_per_rad": drive.stiffness_nm_per_rad,
                "derivative_filter_s": DERIVATIVE_FILTER_S, "period_us": 1000,
                "friction_coulomb_nm": drive.coulomb_friction_nm,
                "friction_torque_dependent": drive.torque_dependent_friction,
                "friction_viscous_nms_per_rad": drive.viscous_friction_nms_per_rad,
                "friction_velocity_band_rad_per_s": 1e-3}

    def ask(request):
        node.outbox.clear()
        node.on_frame("robot", p.SDO_REQUEST_BASE + axis, request, 0)
        (reply,) = [o for o in node.outbox if o.arbitration_id == p.SDO_RESPONSE_BASE + axis]
        return p.decode_sdo(reply.data)

    for name, value in expected.items():
        obj = p.JOINT_OBJECT_BY_NAME[name]
        answer = ask(p.encode_sdo_upload_request(obj))
        assert not answer.is_abort, name
        got = p.unpack_value(obj, answer.data)
        assert got == (value if obj.kind != "f" else p.float32(value)), name
        refused = ask(p.encode_sdo_download(obj, got))
        assert refused.is_abort and refused.abort_code == p.SdoAbort.READ_ONLY, name


def test_in_real_time_the_plants_motor_torques_wait_until_half_a_millisecond_after_sensors(built):
    """run_node then reads a cycle's MOTOR_TORQUE together instead of being woken (and
    preempting a joint) by each: the wait ends torque_gather_s after SENSORS went out,
    or when the cycle is integrated; SYNC never waits for it.  Lockstep never waits."""
    rig = PlantRig(built, pacing="realtime")
    node, t0 = rig.node, 5 * NS
    gather_ns = round(node.config.torque_gather_s * 1e9)
    assert gather_ns == 500_000
    assert not node.frames_wait_for_deadline()              # before any cycle
    node.on_frame("robot", p.SYNC_ID, p.encode_sync(0), t0)
    assert node.frames_wait_for_deadline()
    assert node.deadline_ns(t0) == t0 + gather_ns
    node.handle_timer(t0 + gather_ns - 1)
    assert node.frames_wait_for_deadline()
    node.handle_timer(t0 + gather_ns)
    assert not node.frames_wait_for_deadline()              # later torques wake it
    for a in p.JOINT_NODE_IDS:
        node.on_frame("plant", p.MOTOR_TORQUE_BASE + a, p.encode_motor_torque(0, 0, 0, 1.0),
                      t0 + gather_ns + a)
    assert node.integrated and node.counters.cycles == 1 and node.counters.late_frames == 0
    node.on_frame("robot", p.SYNC_ID, p.encode_sync(1), t0 + NS)
    for a in p.JOINT_NODE_IDS:                               # all in before the wait ended
        node.on_frame("plant", p.MOTOR_TORQUE_BASE + a, p.encode_motor_torque(1, 0, 0, 1.0),
                      t0 + NS + 100_000)
    assert node.integrated and not node.frames_wait_for_deadline()
    lockstep = PlantRig(built)
    lockstep.node.on_frame("robot", p.SYNC_ID, p.encode_sync(0), t0)
    assert not lockstep.node.frames_wait_for_deadline()
