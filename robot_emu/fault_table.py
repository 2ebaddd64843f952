"""Faults injected into the emulated robot, and what it does about them.

Each ``FaultCase`` injects one fault into a real-time run of the nine nodes on
the simulated CAN FD buses (``robot_bus.simulation``): every node is its own
processor, every frame takes its worst-case bit time, so the numbers follow
from the protocol and the nodes' logic alone and are the same on every
machine.  Measured per fault, from the moment it happens:

- noticed: the first node whose state, counters or EMCYs react, and how;
- detected after: whole 1 ms cycles until that reaction (0: within the cycle);
- safe after: ms until every joint still alive is in a safe state (HOLD,
  BRAKED, STOPPED) and the plant brakes every axis whose joint is gone; only
  where the fault needs one (a node or a bus lost);
- blamed: what the robot controller names when it stops the run;
- run: whether the run went on to its end, and how far any link moved from
  the same run without the fault (``deviation_urad``).

``tools/fault_table.py`` prints the table; docs/protocol.md carries it.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Iterable

import numpy as np

from robot_bus import protocol as p
from robot_bus.frames import cycle16_of
from robot_bus.node import Outgoing
from robot_bus.simulation import SimulatedBus
from robot_bus.simulation import Tamper
from robot_controller import CentralTerms
from robot_emu.config import default_scenario
from robot_emu.wiring import Built, RunConfig, build_simulation

PERIOD_NS = 1_000_000
FAULT_CYCLE = 80                  # the fault comes mid-move, at t = 80 ms
DURATION_S = 0.16
SAFE_STATES = {p.JointState.HOLD, p.JointState.BRAKED, p.JointState.STOPPED}


def fault_run_config() -> RunConfig:
    """Real time with its default 20 ms timeout; the default move, cut short."""
    scenario = default_scenario(p.N_AXES)
    return RunConfig(pacing="realtime", timeout_s=0.02, scenario=replace(
        scenario, duration_s=DURATION_S, moves=[replace(scenario.moves[0], start_s=0.02)]))


# --- what a fault does to the frames --------------------------------------------------

def on_frame(cob: int, cycle: int, change: Callable[[Outgoing], list[tuple[Outgoing, int]]]):
    """A tamper rule: frame ``cob`` of ``cycle`` becomes ``change(frame)``."""
    def tamper(_sender: str, out: Outgoing, _t_ns: int):
        if out.arbitration_id == cob and cycle16_of(out.arbitration_id, out.data) == cycle & 0xFFFF:
            return change(out)
        return [(out, 0)]
    return tamper


def silence(role: str, from_ns: int):
    def tamper(_sender: str, out: Outgoing, t_ns: int):
        return [] if out.role == role and t_ns >= from_ns else [(out, 0)]
    return tamper


def _command(cycle: int, built: Built, shift_axis: int | None = None,
             shift_rad: float = 0.0) -> bytes:
    """COMMAND(cycle) as the robot controller sends it, one set-point shifted."""
    q2d = built.trajectory.sample(cycle * PERIOD_NS / 1e9)
    if shift_axis is not None:
        q2d[shift_axis - 1] += shift_rad
    g = CentralTerms(built.model).gravity_nm(q2d)
    return p.encode_command(cycle, p.CommandMode.TRACK, p.ENABLE_MASK_ALL, q2d.tolist(),
                            g.tolist())


@dataclass(frozen=True)
class FaultCase:
    """One fault: frames of cycle ``FAULT_CYCLE`` tampered with from the start, and/or
    something done at the moment the robot controller starts that cycle."""

    key: str
    fault: str
    tamper: Callable[[Built], Tamper] | None = None
    at_fault: Callable[[SimulatedBus, Built, int], None] | None = None   # (sim, built, t_ns)
    lost: tuple[str, ...] = ()        # nodes the fault takes away (their axes must brake)

    @property
    def needs_safe_state(self) -> bool:
        return bool(self.lost) or self.key.endswith("silent")


def _kill(name):
    return lambda sim, _b, t: sim.kill(name, t)


def _foreign(frames):
    """Frames from a sender that is none of the nodes: [(delay after the fault, role, cob,
    payload)]."""
    def inject(sim, built, t):
        for dt_ns, role, cob, data in frames(built):
            sim.inject(t + dt_ns, role, cob, data, fd=len(data) > 8 or cob == p.COMMAND_ID)
    return inject


def _replace(cob: int, payload: Callable[[Built], bytes]):
    return lambda b: on_frame(cob, K, lambda o: [(Outgoing(o.role, o.arbitration_id, payload(b),
                                                           o.fd), 0)])


K = FAULT_CYCLE
_J4 = 4
_HALF_CYCLE_NS = PERIOD_NS // 2
CASES: tuple[FaultCase, ...] = (
    FaultCase("joint-killed", "joint 4 killed (its process dies)", at_fault=_kill("joint-4"),
              lost=("joint-4",)),
    FaultCase("joint-hung", "joint 4 hung for 50 ms (SIGSTOP, then SIGCONT)",
              at_fault=lambda sim, _b, t: sim.stall("joint-4", t, 50 * PERIOD_NS),
              lost=("joint-4",)),
    FaultCase("plant-killed", "plant killed", at_fault=_kill("plant"), lost=("plant",)),
    FaultCase("controller-killed", "robot controller killed",
              at_fault=_kill("robot-controller"), lost=("robot-controller",)),
    FaultCase("command-lost", "COMMAND(k) lost",
              tamper=lambda b: on_frame(p.COMMAND_ID, K, lambda o: [])),
    FaultCase("sensors-lost", "SENSORS(k) of joint 4 lost",
              tamper=lambda b: on_frame(p.SENSORS_BASE + _J4, K, lambda o: [])),
    FaultCase("status-lost", "STATUS(k) of joint 4 lost",
              tamper=lambda b: on_frame(p.STATUS_BASE + _J4, K, lambda o: [])),
    FaultCase("command-late", "COMMAND(k) 0.6 ms late (after the joints' 0.4 ms grace)",
              tamper=lambda b: on_frame(p.COMMAND_ID, K, lambda o: [(o, 600_000)])),
    FaultCase("torque-late", "MOTOR_TORQUE(k) of joint 4 1.5 ms late",
              tamper=lambda b: on_frame(p.MOTOR_TORQUE_BASE + _J4, K,
                                        lambda o: [(o, 1_500_000)])),
    FaultCase("command-duplicated", "COMMAND(k) duplicated",
              tamper=lambda b: on_frame(p.COMMAND_ID, K, lambda o: [(o, 0), (o, 50_000)])),
    FaultCase("sensors-reordered", "SENSORS(k) of joint 4 after SENSORS(k+1)",
              tamper=lambda b: on_frame(p.SENSORS_BASE + _J4, K, lambda o: [(o, 1_100_000)])),
    FaultCase("command-second-sender",
              "a second sender's COMMAND(k+1), half a cycle early, joint 4 1 mrad off",
              at_fault=_foreign(lambda b: [(_HALF_CYCLE_NS, "robot", p.COMMAND_ID,
                                            _command(K + 1, b, _J4, 1e-3))])),
    FaultCase("sync-second-sender", "a second sender's SYNC, 1000 cycles ahead",
              at_fault=_foreign(lambda b: [(_HALF_CYCLE_NS, "robot", p.SYNC_ID,
                                            p.encode_sync(K + 1000))])),
    FaultCase("torque-second-sender",
              "a second sender's MOTOR_TORQUE(k) of joint 4 at the wire's maximum",
              at_fault=_foreign(lambda b: [(100_000, "plant", p.MOTOR_TORQUE_BASE + _J4,
                                            p.encode_motor_torque(K, 0, 0,
                                                                  p.PLANT_TORQUE_RANGE_NM[1]))])),
    FaultCase("wrong-length", "12-byte frames on COMMAND's and joint 5's EMCY COB-ID",
              at_fault=_foreign(lambda b: [(100_000, "robot", p.COMMAND_ID, bytes(12)),
                                           (120_000, "robot", p.EMCY_BASE + 5, bytes(12))])),
    FaultCase("setpoint-jump", "COMMAND(k) with joint 4's set-point 0.1 rad off",
              tamper=_replace(p.COMMAND_ID, lambda b: _command(K, b, _J4, 0.1))),
    FaultCase("sensors-implausible", "SENSORS(k) of joint 4 reading the wire's maximum q2",
              tamper=_replace(p.SENSORS_BASE + _J4, lambda b: p.encode_sensors(
                  K, 0, 0.0, p.POSITION_RANGE_RAD[1], 0.0))),
    FaultCase("robot-bus-silent", "the robot bus falls silent (every frame lost from k on)",
              at_fault=lambda sim, _b, t: setattr(sim, "tamper", silence("robot", t))),
    FaultCase("plant-bus-silent", "the plant bus falls silent (every frame lost from k on)",
              at_fault=lambda sim, _b, t: setattr(sim, "tamper", silence("plant", t))),
)
CASE_BY_KEY = {c.key: c for c in CASES}


# --- measuring ------------------------------------------------------------------------

@dataclass
class FaultResult:
    key: str
    fault: str
    noticed_by: str | None = None
    noticed: str | None = None
    detected_after_cycles: int | None = None
    fault_by: str | None = None            # the first node that declared a fault (failure)
    fault_after_cycles: int | None = None
    safe_after_ms: float | None = None
    safe_state: str | None = None
    blamed: str | None = None
    run_completed: bool = False
    exit_codes: dict = field(default_factory=dict)
    deviation_urad: float | None = None    # largest |q2 - q2 undisturbed| after the fault
    rejected: dict = field(default_factory=dict)    # node -> {reason: count}

    def to_dict(self) -> dict:
        return asdict(self)


def _signature(node) -> tuple:
    c = node.counters
    return (node.failure, getattr(node, "state", None), getattr(node, "phase", None),
            c.rejected_frames, c.late_frames, c.missed_cycles, len(node.emcy_sent),
            tuple(node.brakes.tolist()) if hasattr(node, "brakes") else None)


def _reaction(node, before: tuple) -> str:
    """What changed in ``node`` since ``before``, in words."""
    now = _signature(node)
    if now[0] != before[0] and node.failure:
        return node.failure
    if now[1] != before[1]:
        return f"{node.state.name}"
    if now[2] != before[2]:
        return f"phase {node.phase}"
    if now[3] != before[3]:
        return ", ".join(sorted(node.counters.rejected_by_reason))
    if now[4] != before[4]:
        return "a late frame"
    if now[5] != before[5]:
        return "a missed cycle"
    if now[6] != before[6]:
        code, detail = node.emcy_sent[-1]
        return f"EMCY 0x{code:04x} ({p.EmcyCode(code).name}, detail {detail})"
    return "brakes engaged"


class _Observer:
    """Starts the fault when the controller starts cycle FAULT_CYCLE, then watches."""

    def __init__(self, nodes: dict, case: FaultCase, built: Built):
        self.nodes = nodes
        self.case = case
        self.built = built
        self.t_fault_ns: int | None = None
        self.before: dict | None = None
        self.noticed: tuple[str, str, int] | None = None
        self.faulted: tuple[str, int] | None = None
        self.safe_at_ns: int | None = None
        self.safe_state: str | None = None

    def __call__(self, sim: SimulatedBus) -> None:
        t = sim.now_ns
        if self.t_fault_ns is None:
            if self.nodes["robot-controller"].cycle < FAULT_CYCLE:
                self.before = {n: _signature(node) for n, node in self.nodes.items()}
                return
            self.t_fault_ns = t
            if self.case.at_fault is not None:
                self.case.at_fault(sim, self.built, t)
        if self.noticed is None:
            for name, node in self.nodes.items():
                if name in self.case.lost or _signature(node) == self.before[name]:
                    continue
                self.noticed = (name, _reaction(node, self.before[name]), t)
                break
        if self.faulted is None:
            for name, node in self.nodes.items():
                if name not in self.case.lost and node.failure and not self.before[name][0]:
                    self.faulted = (name, t)
                    break
        if self.safe_at_ns is None and self.case.needs_safe_state and self._safe():
            self.safe_at_ns = t

    def _safe(self) -> bool:
        joints = [(n, node) for n, node in self.nodes.items() if n.startswith("joint-")]
        live = [node for n, node in joints if n not in self.case.lost]
        if any(node.state not in SAFE_STATES for node in live):
            return False
        plant = self.nodes["plant"]
        lost_axes = [n for n, _ in joints if n in self.case.lost]
        if "plant" not in self.case.lost and any(
                not plant.brakes[int(n.split("-")[1]) - 1] for n in lost_axes):
            return False
        states = "/".join(sorted({node.state.name for node in live}))
        self.safe_state = f"joints {states}" + (
            f", {', '.join(lost_axes)} braked by the plant" if lost_axes else "")
        return True


def _run(case: FaultCase | None, config: RunConfig) -> tuple[dict, dict, _Observer | None]:
    built, nodes, sim = build_simulation(config)
    observer = None
    if case is not None:
        observer = _Observer(nodes, case, built)
        sim.observe = observer
        if case.tamper is not None:
            sim.tamper = case.tamper(built)
    sim.run(max_sim_s=DURATION_S + 1.0)
    return nodes, {n: node.report() for n, node in nodes.items()}, observer


def _q2(nodes: dict) -> tuple[np.ndarray, np.ndarray]:
    trace = nodes["plant"].trace
    return np.asarray(trace["cycle"]), np.asarray(trace["q2_rad"])


def measure(case: FaultCase, clean: dict | None = None, config: RunConfig | None = None
            ) -> FaultResult:
    config = config or fault_run_config()
    if clean is None:
        clean = _run(None, config)[0]
    nodes, reports, obs = _run(case, config)
    r = FaultResult(case.key, case.fault)
    if obs.noticed is not None:
        r.noticed_by, r.noticed, t = obs.noticed
        r.detected_after_cycles = int((t - obs.t_fault_ns) // PERIOD_NS)
    if obs.faulted is not None:
        r.fault_by = obs.faulted[0]
        r.fault_after_cycles = int((obs.faulted[1] - obs.t_fault_ns) // PERIOD_NS)
    if obs.safe_at_ns is not None:
        r.safe_after_ms = round((obs.safe_at_ns - obs.t_fault_ns) / 1e6, 3)
        r.safe_state = obs.safe_state
    ctrl = reports["robot-controller"]
    r.blamed = ctrl["failure"] if ctrl["exit_code"] != 0 else None
    r.exit_codes = {n: rep["exit_code"] for n, rep in reports.items()}
    n_cycles = config.n_cycles
    r.run_completed = (all(code == 0 for code in r.exit_codes.values())
                       and ctrl["cycles_sent"] == n_cycles)
    r.rejected = {n: dict(rep["rejected_by_reason"]) for n, rep in reports.items()
                  if rep["rejected_by_reason"]}
    if "plant" not in case.lost:
        (c_clean, q_clean), (c_run, q_run) = _q2(clean), _q2(nodes)
        common = sorted(set(c_clean.tolist()) & set(c_run.tolist()))
        common = [c for c in common if c >= FAULT_CYCLE]
        if common:
            i = {c: n for n, c in enumerate(c_clean.tolist())}
            j = {c: n for n, c in enumerate(c_run.tolist())}
            diff = np.abs(q_run[[j[c] for c in common]] - q_clean[[i[c] for c in common]])
            r.deviation_urad = float(np.max(diff) * 1e6)
    return r


def measure_all(keys: Iterable[str] | None = None,
                progress: Callable[[FaultResult], None] | None = None) -> list[FaultResult]:
    config = fault_run_config()
    clean = _run(None, config)[0]
    out = []
    for case in CASES if keys is None else [CASE_BY_KEY[k] for k in keys]:
        result = measure(case, clean, config)
        out.append(result)
        if progress is not None:
            progress(result)
    return out


# --- the table --------------------------------------------------------------------------

def _angle_text(rad: float) -> str:
    """Two significant digits, in µrad below 1 mrad."""
    return f"{rad * 1e6:.2g} µrad" if rad < 1e-3 else f"{rad * 1e3:.2g} mrad"


def _cycles(n: int) -> str:
    return f"{n} cycle{'' if n == 1 else 's'}"


def _run_text(r: FaultResult) -> str:
    if r.run_completed:
        moved = "" if r.deviation_urad is None else \
            f"; no link more than {_angle_text(r.deviation_urad * 1e-6)} off the undisturbed run"
        return f"went on to its end{moved}"
    lost = CASE_BY_KEY[r.key].lost
    codes = ", ".join(f"{n} exit {c}" for n, c in r.exit_codes.items()
                      if c not in (0, None) and n not in lost)
    return "stopped" + (f" ({codes})" if codes else "")


def format_table(results: list[FaultResult]) -> str:
    """The measured fault table, as Markdown."""
    lines = ["| fault | first noticed | fault declared | safe state | the controller blames "
             "| the run |",
             "|---|---|---|---|---|---|"]
    for r in results:
        noticed = "nobody" if r.noticed_by is None else \
            f"{r.noticed_by} after {_cycles(r.detected_after_cycles)}: {r.noticed}"
        declared = "-" if r.fault_by is None else \
            f"{r.fault_by} after {_cycles(r.fault_after_cycles)}"
        if r.safe_after_ms is not None:
            safe = f"after {r.safe_after_ms:.1f} ms: {r.safe_state}"
        else:
            safe = "never" if CASE_BY_KEY[r.key].needs_safe_state else "not needed"
        lines.append(f"| {r.fault} | {noticed} | {declared} | {safe} | {r.blamed or '-'} | "
                     f"{_run_text(r)} |")
    return "\n".join(lines)
