#!/usr/bin/env python3
"""Fuzz the bus nodes (joint DSP, plant, robot controller) with hostile frames.

Every node is a state machine fed through ``on_frame`` / ``on_timer``.  This
tool brings one node at a time into its running state with the frames a real
peer sends, interleaves frames from one of three generators, and checks the
node's invariants after every call:

- ``random``: random COB-IDs (11-bit and out-of-range ints), lengths 0..64
  (also non-CAN lengths), bytes and roles;
- ``mutated``: the session's valid frames with bit flips, truncation,
  extension, shifted cycle counters, duplicates, reordering, drops, delays
  (time jumps), a second sender, the wire's extreme values and set-points
  just outside the joint's position range;
- ``adversarial``: targeted frames: SDO writes of every object with extreme
  and contradictory values, NMT in every order and to every id, set-point
  jumps, far-future cycles, SYNC jumps by millions, MOTOR_TORQUE on
  0x300/0x308/0x37f, forged EMCY/STATUS/HEARTBEAT, frames on the wrong bus.

The valid traffic: one run of the nine nodes in a deterministic in-memory
loop is recorded per pacing (lockstep and real time; every node's input
frames with their times).  Joints and the plant get their recorded input
replayed; the controller gets a reactive peer (heartbeats, SDO answers,
STATUS(k) per COMMAND(k)), because it handshakes with its peers.  Joint
episodes run both kernel variants (fixed, float).

Invariants, after every on_frame / on_timer / next_deadline_ns / stop call:

- no exception escapes; next_deadline_ns() is None or an int, and a deadline
  that stays in the past after on_timer is a busy loop ("timer storm");
- every outgoing frame decodes, has its kind's length, format (FD or classic)
  and bus, carries only the sender's own COB-IDs and finite numbers (the
  codec's invalid marker in a measurement excepted);
- counters never go backwards; a node is done only after stop() or an NMT
  STOP (on the robot bus) addressed to it;
- joint: state changes only along JOINT_STATE_EDGES (every assignment is
  traced); after stop() / NMT STOP it stays STOPPED until NMT START or
  reset node; its
  MOTOR_TORQUE has |tau_m| <= the drive's rating, and BRAKE with tau_m == 0
  in any state but OPERATIONAL/HOLD; the set-point the law runs on never
  moves faster than the axis's peak velocity between two law cycles; it
  does not freeze (no MOTOR_TORQUE for FREEZE_CYCLES genuine SENSORS);
- plant: state finite; applied torque (what plant.step gets, brakes
  applied, and ``last_tau_applied_nm``) within each drive's limit; plant
  time covers at most the SYNC cycles it accepted (lockstep: one per SYNC;
  real time: never ahead of the clock); it does not freeze;
- controller: SYNC cycles count up by one, COMMAND carries the SYNC's
  cycle, set-points stay within the limits and the peak velocity; no frame
  faults it (a lost genuine frame or a stall past a timeout may).

    python tools/fuzz_nodes.py --frames-per-node 1000000 [--nodes joint,plant,controller]
                               [--seed N] [--asan] [--json] [--out DIR]
    python tools/fuzz_nodes.py --replay out/fuzz/first-violation.json [--minimize]

Progress goes to stderr; at the end a table per node.  Exit status 1 if any
invariant broke; the first violation (seed, episode, frame index and the
frame sequence that led to it) is written to ``<out>/first-violation.json``,
and one file per distinct violation next to it, for ``--replay``.

``--asan`` builds the C kernel (fixed and float variants) with
``-fsanitize=address,undefined -fno-sanitize-recover=all`` into a temporary
``c_kernels`` package, puts it first on PYTHONPATH and runs the same fuzz in
a child process under ``LD_PRELOAD=libasan.so``; nothing in the tree changes.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import inspect
import json
import math
import os
import random
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
import traceback
from collections import deque
from pathlib import Path
from typing import Callable, Iterable

# before numpy loads: a multi-threaded OpenBLAS on a busy 2-core host makes the joint's
# gain validation (small expm) a thousand times slower
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

ROOT = Path(__file__).resolve().parents[1]
try:
    import robot_bus  # noqa: F401
except ImportError:        # not installed: the checkout (appended, so PYTHONPATH still wins)
    sys.path.append(str(ROOT))

from robot_bus import protocol as p  # noqa: E402

KINDS = ("joint", "plant", "controller")
GENERATORS = ("random", "mutated", "adversarial")
VARIANTS = ("fixed", "float")
NODE_FILES = ("joint_dsp/node.py", "plant/node.py", "robot_controller/node.py",
              "robot_bus/node.py")
# genuine cycles without any cyclic output before a live node counts as frozen
FREEZE_CYCLES = 200
# on_timer calls at one instant before a deadline that never moves is a busy loop
TIMER_STORM_CALLS = 50
TIMER_RETRY_NS = 1_000
# a single call may integrate at most this many plant periods before the harness aborts it
LEAP_ABORT_STEPS = 3
# real time: plant time may lead the clock since its first SYNC by the open cycle, one
# cycle of jitter and one more of slack, no more
CLOCK_LEAD_PERIODS = 3
CALL_TIME_LIMIT_S = 20.0
FRAME_NS = {"lockstep": 40_000, "realtime": 20_000}   # recording loop: time per delivered frame
INT16_MIN, INT16_MAX = p.INT16
INT32_MIN, INT32_MAX = p.INT32
POS_LSB = p.POSITION_LSB_RAD
TAU_LSB = p.PLANT_TORQUE_LSB_NM
OUT_OF_RANGE_IDS = (-1, -0x800, 0x800, 0x801, 0x880, 0xA00, 0x1200, 0x1301, 0x1FFFFFFF,
                    2 ** 31 - 1, 2 ** 31, 2 ** 32 + 0x200, -2 ** 31, 2 ** 63)
CAN_FD_LENGTHS = (12, 16, 20, 24, 32, 48, 64)
NON_CAN_LENGTHS = tuple(n for n in range(9, 64) if n not in CAN_FD_LENGTHS)


def enc_command(cycle, mode, mask, q2d, gravity) -> bytes:
    """COMMAND bytes (the codec returned (bytes, saturated) before protocol 1.1)."""
    r = p.encode_command(cycle & 0xFFFFFFFF, mode, mask, list(q2d), list(gravity))
    return r[0] if isinstance(r, tuple) else r


@functools.lru_cache(maxsize=4096)
def rel(path: str) -> str:
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return path


# --- valid traffic: one recorded session ------------------------------------------------

def session_config(duration_s: float = 0.5, pacing: str = "lockstep"):
    """A short run whose set-points stay well inside every axis's peak velocity."""
    from robot_emu.wiring import RunConfig
    doc = RunConfig(pacing=pacing).to_doc()
    s = doc["scenario"]
    s["duration_s"] = duration_s
    initial = s["initial_q2_deg"]
    move = s["moves"][0]
    # a quarter of the default move in 0.3 s: below 0.45 of every axis's peak velocity, so a
    # set-point one cycle stale (duplicated, shifted COMMAND) is still not a jump
    move["target_deg"] = [q0 + 0.25 * (t - q0) for q0, t in zip(initial, move["target_deg"])]
    move["start_s"] = min(0.05, duration_s / 4)
    move["duration_s"] = 0.3
    return RunConfig.from_doc(doc)


def record_session(cfg) -> dict:
    """Run the nine nodes in a deterministic in-memory loop; record every node's inputs.

    Each delivered frame costs ``FRAME_NS`` of emulated time, so a lockstep cycle
    (23 frames) takes about 1 ms and timers see plausible times.
    """
    from robot_emu.wiring import NODE_NAMES, Built, build_node, prepare
    cfg = prepare(cfg)
    built = Built(cfg)
    nodes = {n: build_node(n, built) for n in NODE_NAMES}
    subs = {n: node.subscriptions() for n, node in nodes.items()}
    inbox = {n: deque() for n in nodes}
    inputs: dict[str, list] = {n: [] for n in nodes}
    step = FRAME_NS[cfg.pacing]
    now = 0

    def route(sender: str) -> None:
        node = nodes[sender]
        for out in node.outbox:
            for name, want in subs.items():
                if name == sender or nodes[name].done:
                    continue
                ids = want.get(out.role, ())
                if ids is None or out.arbitration_id in ids:
                    inbox[name].append((out.role, out.arbitration_id, bytes(out.data)))
        node.outbox.clear()

    for n, node in nodes.items():
        node.start(now)
        route(n)
    limit = int((cfg.scenario.duration_s + 60.0) * 1e9)
    while any(not node.done for node in nodes.values()):
        progressed = False
        for n, node in nodes.items():
            if node.done:
                inbox[n].clear()
                continue
            while inbox[n] and not node.done:
                role, cob, data = inbox[n].popleft()
                now += step
                inputs[n].append((role, cob, data, now))
                node.on_frame(role, cob, data, now)
                route(n)
                progressed = True
            d = node.next_deadline_ns()
            if d is not None and d <= now and not node.done:
                node.on_timer(now)
                route(n)
                progressed = True
        if not progressed:
            deadlines = [node.next_deadline_ns() for node in nodes.values() if not node.done]
            deadlines = [d for d in deadlines if d is not None]
            if not deadlines:
                break
            now = max(now + 1, min(deadlines))
        if now > limit:
            raise RuntimeError("the recording run did not finish")
    bad = {n: node.exit_code for n, node in nodes.items() if node.exit_code != 0}
    if bad:
        raise RuntimeError(f"the recording run failed: {bad}; "
                           f"{[(n, nodes[n].failure) for n in bad]}")
    model = built.model
    drives = {"motor_torque_limit_nm": [d.motor_torque_limit_nm for d in model.drives],
              "max_velocity_rad_per_s": [getattr(d, "max_velocity_rad_per_s", math.inf)
                                         for d in model.drives],
              "position_limits_rad": [[float(v) for v in d.position_limits_rad]
                                      for d in model.drives]}
    session = {"version": 1, "config": json.loads(cfg.to_json()), "pacing": cfg.pacing,
               "drives": drives, "n_cycles": cfg.n_cycles,
               "inputs": {n: [[r, c, d.hex(), t] for r, c, d, t in ev]
                          for n, ev in inputs.items()}}
    _check_session_velocity(session)
    return session


def _check_session_velocity(session: dict) -> None:
    """The genuine set-points must obey the velocity limits the joints enforce."""
    vmax = session["drives"]["max_velocity_rad_per_s"]
    period = session["config"]["period_s"]
    last = None
    for role, cob, data, _t in session["inputs"]["joint-1"]:
        if cob == p.COMMAND_ID:
            q = p.decode_command(bytes.fromhex(data)).q2d_rad
            if last is not None:
                for a in range(p.N_AXES):
                    if abs(q[a] - last[a]) > 0.45 * vmax[a] * period:
                        raise RuntimeError(f"the session's own set-points move axis {a + 1} "
                                           f"faster than 0.45 of its peak velocity")
            last = q


def save_session(session, path: Path) -> None:
    """One session or a list of them (JSON)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    strip = lambda s: {k: v for k, v in s.items() if not k.startswith("_")}  # noqa: E731
    doc = [strip(s) for s in session] if isinstance(session, list) else strip(session)
    path.write_text(json.dumps(doc))


def load_session(path: Path):
    return json.loads(Path(path).read_text())


def session_inputs(session: dict, name: str) -> list[tuple[str, int, bytes, int]]:
    cache = session.setdefault("_decoded", {})
    if name not in cache:
        cache[name] = [(r, c, bytes.fromhex(d), t) for r, c, d, t in session["inputs"][name]]
    return cache[name]


# --- nodes and their instrumentation -------------------------------------------------------

_BUILT: dict = {}


def _built(session: dict, variant: str, hold_forever: bool):
    key = (id(session), variant, hold_forever)
    if key not in _BUILT:
        from robot_emu.wiring import Built, RunConfig
        doc = json.loads(json.dumps(session["config"]))
        doc["scenario"]["variant"] = variant
        doc["hold_forever"] = hold_forever
        for j in (doc.get("derived") or {}).get("joints", []):
            j["variant"] = variant
        _BUILT[key] = Built(RunConfig.from_doc(doc))
    return _BUILT[key]


def node_name(kind: str, axis: int) -> str:
    return {"joint": f"joint-{axis}", "plant": "plant", "controller": "robot-controller"}[kind]


def make_node(kind: str, session: dict, axis: int = 1, variant: str = "fixed", record=True):
    """A fresh node built as the tests build it (``build_node(name, Built(config))``)."""
    from robot_emu.wiring import build_node
    built = _built(session, variant, hold_forever=(kind == "controller"))
    return build_node(node_name(kind, axis), built, record=record)


_MISSING = object()
_TRACED: dict[type, type] = {}


def _caller(depth: int) -> str:
    """file:line of the node code that made this call (skips frames of this tool)."""
    f = sys._getframe(depth)
    while f is not None and f.f_code.co_filename == __file__:
        f = f.f_back
    if f is None:
        return "?"
    where = f"{rel(f.f_code.co_filename)}:{f.f_lineno} ({f.f_code.co_name})"
    b = f.f_back     # and who called it: the helpers (_set_state, fault, emcy) serve many
    if b is not None and b.f_code.co_filename != __file__:
        where = f"{rel(b.f_code.co_filename)}:{b.f_lineno} ({b.f_code.co_name}) -> {where}"
    return where


def _tracing_property(attr: str):
    key = "_fz_" + attr

    def get(self):
        try:
            return self.__dict__[key]
        except KeyError:
            raise AttributeError(attr) from None

    def set_(self, value):
        d = self.__dict__
        old = d.get(key, _MISSING)
        d[key] = value
        log = d.get("_fz_log")
        if log is not None and old is not _MISSING and value != old:
            log.append((attr, old, value, _caller(2)))
    return property(get, set_)


def instrument(node):
    """Trace every assignment of ``state`` and ``done`` (with the line that made it) and
    the state at each ``send``, without touching the node's code: the instance gets a
    subclass of its own class with two data descriptors."""
    cls = type(node)
    if cls not in _TRACED:
        ns = {}
        for attr in ("state", "done", "failure"):
            if not isinstance(inspect.getattr_static(cls, attr, None), property):
                ns[attr] = _tracing_property(attr)
        _TRACED[cls] = type(cls.__name__, (cls,), ns)
    traced = _TRACED[cls]
    values = {a: node.__dict__.pop(a) for a in ("state", "done", "failure") if a in node.__dict__}
    node.__class__ = traced
    for a, v in values.items():
        if isinstance(inspect.getattr_static(traced, a, None), property) and \
                a in traced.__dict__:
            node.__dict__["_fz_" + a] = v
        else:
            node.__dict__[a] = v
    node.__dict__["_fz_log"] = []
    meta: dict[int, tuple] = {}
    node.__dict__["_fz_send_meta"] = meta
    original = node.send

    def send(*args, **kw):
        original(*args, **kw)
        if node.outbox:
            meta[id(node.outbox[-1])] = (getattr(node, "state", None), _caller(2))
    node.send = send
    return node


class _Leap(BaseException):
    """Raised from inside plant.step when one call integrates too many periods."""


# --- violations ------------------------------------------------------------------------------

@dataclasses.dataclass
class Violation:
    node: str
    kind: str
    invariant: str
    message: str
    where: str = ""
    seed: int | None = None
    episode: int | None = None
    generator: str | None = None
    frame_index: int | None = None
    replay_file: str | None = None
    log_length: int | None = None

    @property
    def signature(self) -> tuple:
        return (self.kind, self.invariant, self.where, _shape(self.message))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def line(self) -> str:
        at = f" at {self.where}" if self.where else ""
        return f"{self.node}: {self.invariant}{at}: {self.message}"


def _shape(message: str) -> str:
    """A message without its numbers and data (what tells two violations apart)."""
    import re
    text = re.sub(r"0x[0-9a-f]+|[-+]?\d+(\.\d+)?(e[-+]?\d+)?|b'[^']*'|\[[^]]*\]", "#", message)
    return " ".join(text.split()[:2])     # e.g. "failure='joint-# left"


def _exception_where(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in frames if rel(f.filename) != f.filename and not rel(f.filename).startswith("tools/")]
    node = [f for f in ours if rel(f.filename) in NODE_FILES]
    parts = []
    if node:
        f = node[-1]
        parts.append(f"{rel(f.filename)}:{f.lineno} ({f.name})")
    if ours and (not node or ours[-1] is not node[-1]):
        f = ours[-1]
        parts.append(f"raised in {rel(f.filename)}:{f.lineno} ({f.name})")
    return ", ".join(parts)


# --- invariants ------------------------------------------------------------------------------

_ROBOT_FRAMES = {"NMT", "SYNC", "EMCY", "STATUS", "COMMAND", "SDO_RESPONSE", "SDO_REQUEST",
                 "HEARTBEAT"}
_STOP_STATES = None


# SI properties of decoded frames; the measurements among them may be NaN by design
# (protocol 1.1: the type's minimum marks an invalid reading), the commands never
_SI_FIELDS = ("q2d_rad", "gravity_nm", "tau_m_nm", "q1_rad", "q2_rad", "tau_nm")
_MEASUREMENTS = {"STATUS": ("q2_rad", "tau_nm", "tau_m_nm"),
                 "SENSORS": ("q1_rad", "q2_rad", "tau_nm")}


def _finite_fields(value, frame: str = "") -> list[str]:
    """Numbers of a decoded frame that are not finite (measurement markers excepted)."""
    bad = []
    if dataclasses.is_dataclass(value):
        fields = vars(value)
    elif hasattr(value, "_asdict"):       # the cyclic frames decode to NamedTuples
        fields = value._asdict()
    else:
        fields = None
    if fields is None:
        items = [("value", value)]
    else:
        items = list(fields.items())
        for name in _SI_FIELDS:
            if name not in fields and hasattr(type(value), name):
                items.append((name, getattr(value, name)))
    allowed_nan = _MEASUREMENTS.get(frame, ())
    for name, v in items:
        for x in (v if isinstance(v, tuple) else (v,)):
            if isinstance(x, float) and not math.isfinite(x) and not (
                    math.isnan(x) and name in allowed_nan):
                bad.append(f"{name}={x}")
    return bad


def _own_ids(kind: str, axis: int) -> set[int]:
    if kind == "joint":
        n = axis
        return {p.STATUS_BASE + n, p.MOTOR_TORQUE_BASE + n, p.EMCY_BASE + n,
                p.SDO_RESPONSE_BASE + n, p.HEARTBEAT_BASE + n}
    if kind == "plant":
        n = p.PLANT_NODE_ID
        return {p.SENSORS_BASE + a for a in p.JOINT_NODE_IDS} | {
            p.EMCY_BASE + n, p.SDO_RESPONSE_BASE + n, p.HEARTBEAT_BASE + n}
    n = p.CONTROLLER_NODE_ID
    return {p.NMT_ID, p.SYNC_ID, p.COMMAND_ID, p.EMCY_BASE + n, p.HEARTBEAT_BASE + n,
            p.SDO_RESPONSE_BASE + n} | {p.SDO_REQUEST_BASE + i for i in
                                         (*p.JOINT_NODE_IDS, p.PLANT_NODE_ID)}


class Checker:
    """The invariants of one node, checked after every call (``after``)."""

    def __init__(self, kind: str, node, session: dict, axis: int = 1):
        from joint_dsp.node import JOINT_STATE_EDGES
        self.kind, self.node, self.axis = kind, node, axis
        self.edges = JOINT_STATE_EDGES
        drives = session["drives"]
        self.period_s = session["config"]["period_s"]
        self.period_ns = int(round(self.period_s * 1e9))
        self.torque_limit = drives["motor_torque_limit_nm"]
        self.vmax = drives["max_velocity_rad_per_s"]
        self.own_ids = _own_ids(kind, axis)
        self.counters = self._counters()
        self.stop_asked = False          # stop() or NMT STOP for this node: done is allowed
        self._done_reported = False
        self.stop_latched = False        # joint: stays STOPPED until NMT START or reset
        self.liveness_excused = ""       # controller: a genuine frame lost or a stall
        self.freeze_excused_until = -1   # plant: a lost MOTOR_TORQUE stalls lockstep up to a timeout
        self.timeout_ns = int(session["config"]["timeout_s"] * 1e9)
        self.now = 0
        self.genuine_since_output = 0
        self.last_deadline = None
        self.prev_setpoint = None        # joint: (cycle, q2d) of the last law evaluation
        self.last_sync_cycle = None      # controller: cycle of its last SYNC
        self.last_command = None         # controller: (cycle, q2d) of its last COMMAND
        self.plant_t0 = None
        self.accepted_syncs = 0
        self.steps_allowed_in_call = 0
        self.syncs_before_call = 0
        self.accepted_last = None        # plant: cycle of the last SYNC it accepted
        self.first_sync_ns = self.last_sync_ns = None   # plant: when it accepted SYNCs
        self.accepted_cycles = 0         # plant: the periods those SYNCs may open
        self.call_sync = None            # plant: the cycle of this call's valid SYNC
        self.steps_in_call = 0
        self.step_torques: list = []
        if kind == "plant":
            self._wrap_plant()
            self.plant_t0 = self.plant_t_start = node.plant.time_s
            self._ahead_reported = False

    # -- plant: watch what is integrated
    def _wrap_plant(self) -> None:
        plant = self.node.plant
        original = plant.step

        def step(tau_m_nm, period_s):
            import numpy as np
            self.steps_in_call += 1
            tau = np.array(tau_m_nm, dtype=float, copy=True)
            effective = np.where(plant.brakes, 0.0, tau)
            self.step_torques.append((effective, _caller(2)))
            if self.steps_in_call > LEAP_ABORT_STEPS + self.steps_allowed_in_call:
                raise _Leap(f"one call integrated more than "
                            f"{LEAP_ABORT_STEPS + self.steps_allowed_in_call} periods")
            return original(tau_m_nm, period_s)
        plant.step = step

    def _counters(self) -> dict:
        c = self.node.counters
        d = {k: v for k, v in vars(c).items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
        d["rejected_by_reason"] = dict(getattr(c, "rejected_by_reason", {}) or {})
        return d

    def excuse_loss(self, now: int, why: str) -> None:
        """A genuine frame was lost or time jumped: timeouts that follow are legitimate."""
        if self.kind == "controller":
            self.liveness_excused = why
        self.freeze_excused_until = now + 2 * self.timeout_ns
        self.genuine_since_output = 0

    def before(self, what: str, role: str | None, cob: int | None, data: bytes | None,
               genuine: bool, now: int = 0) -> None:
        self.steps_allowed_in_call = 0
        if self.kind == "plant":      # what may be integrated before the call is aborted
            backlog = max(0, self.accepted_cycles - round((self.node.plant.time_s - self.plant_t0)
                                                          / self.period_s))
            self.steps_allowed_in_call = backlog
            if self.node.config.pacing != "lockstep" and self.last_sync_ns is not None:
                self.steps_allowed_in_call += max(0, now - self.last_sync_ns) // self.period_ns
        self.now = now
        self.syncs_before_call = self.accepted_syncs
        self.rejected_before_call = self.node.counters.rejected_frames
        self.call_sync = None
        if self.kind == "plant" and cob == p.SYNC_ID and role == "robot" and data is not None:
            try:
                self.call_sync = p.decode_sync(data)
            except p.ProtocolError:
                pass
        self.steps_in_call = 0
        self.step_torques.clear()
        self.node._fz_log.clear()
        self.call_nmt = None
        if cob == p.NMT_ID and data is not None and len(data) == 2 and role == "robot":
            try:
                cmd, target = p.decode_nmt(data)
            except p.ProtocolError:
                cmd = None
            mine = {"joint": self.axis, "plant": p.PLANT_NODE_ID}.get(self.kind)
            if cmd is not None and mine is not None and target in (0, mine):
                self.call_nmt = cmd
                if cmd == p.NmtCommand.STOP:
                    self.stop_asked = True
                    self.stop_latched = True
                elif cmd in (p.NmtCommand.START, p.NmtCommand.RESET_NODE):
                    self.stop_latched = False      # the two NMT commands that end a stop
        if what == "stop":
            self.stop_asked = True
            self.stop_latched = True
        if genuine:
            if self.kind == "joint" and cob == p.SENSORS_BASE + self.axis and role == "plant":
                self.genuine_since_output += 1
            elif self.kind == "plant" and cob == p.SYNC_ID:
                self.genuine_since_output += 1

    def after(self, what: str, exc: BaseException | None) -> list[Violation]:
        node, v = self.node, []
        add = lambda inv, msg, where="": v.append(Violation(node.name, self.kind, inv, msg, where))  # noqa: E731
        if isinstance(exc, _Leap):
            where = self.step_torques[-1][1] if self.step_torques else ""
            add("plant time leap", f"{what}: {exc}", where)
        elif isinstance(exc, _CallTimeout):
            add(f"{what} too slow", str(exc), _exception_where(exc))
        elif exc is not None:
            add(f"exception in {what}", f"{type(exc).__name__}: {exc}", _exception_where(exc))
        # outbox, as the runner would flush it
        outbox = list(node.outbox)
        node.outbox.clear()
        node.counters.frames_sent += len(outbox)
        meta = node._fz_send_meta
        for out in outbox:
            state, where = meta.get(id(out), (getattr(node, "state", None), ""))
            self._check_frame(out, state, where, add)
        meta.clear()
        # state machine
        for attr, old, new, where in node._fz_log:
            if attr == "state" and self.kind == "joint":
                if new not in (p.JointState.OPERATIONAL, p.JointState.HOLD):
                    self.prev_setpoint = None     # not driven: the next start is a new one
                if new not in self.edges.get(old, ()):
                    add("joint state edge", f"{_name(old)} -> {_name(new)} is not in "
                        f"JOINT_STATE_EDGES", where)
                if self.stop_latched and new != p.JointState.STOPPED:
                    add("left STOPPED without NMT START", f"{_name(old)} -> {_name(new)}", where)
            if attr == "done" and new and not self.stop_asked and not self.liveness_excused:
                self._done_reported = True
                add("done without being asked to stop",
                    f"failure={getattr(node, 'failure', None)!r}", where)
        if node.done and not self.stop_asked and not self.liveness_excused and \
                not self._done_reported:     # done without a traced assignment
            self._done_reported = True
            add("done without being asked to stop", f"failure={getattr(node, 'failure', None)!r}")
        if self.kind == "joint":
            self._after_joint(what, add)
        elif self.kind == "plant":
            self._after_plant(what, exc, add)
        else:
            self._after_controller(add)
        # deadline
        try:
            d = node.next_deadline_ns()
        except Exception as e:      # noqa: BLE001 - any exception is the finding
            add("exception in next_deadline_ns", f"{type(e).__name__}: {e}", _exception_where(e))
            d = None
        else:
            if d is not None and (not isinstance(d, int) or isinstance(d, bool)):
                add("next_deadline_ns type", f"returned {d!r} ({type(d).__name__})")
                d = None
        self.last_deadline = d
        # counters never go backwards
        now = self._counters()
        for k, old in self.counters.items():
            if k == "rejected_by_reason":
                for reason, n in old.items():
                    if now["rejected_by_reason"].get(reason, 0) < n:
                        add("counter went backwards", f"rejected_by_reason[{reason!r}]: "
                            f"{n} -> {now['rejected_by_reason'].get(reason, 0)}")
            elif now.get(k, 0) < old:
                add("counter went backwards", f"{k}: {old} -> {now.get(k)}")
        self.counters = now
        return v

    def _check_frame(self, out, state, where, add) -> None:
        role, cob, data = out.role, out.arbitration_id, out.data
        what = f"sent 0x{cob:03x} [{len(data)}] {bytes(data).hex()}" if isinstance(cob, int) \
            else f"sent {cob!r}"
        if not isinstance(data, (bytes, bytearray)):
            add("outgoing frame", f"{what}: data is {type(data).__name__}", where)
            return
        try:
            kind, value = p.decode(cob, bytes(data))
        except p.ProtocolError as e:
            add("outgoing frame does not decode", f"{what}: {e}", where)
            return
        except Exception as e:      # noqa: BLE001
            add("outgoing frame does not decode", f"{what}: {type(e).__name__}: {e}", where)
            return
        if len(data) != kind.length:
            add("outgoing frame length", f"{what}: {kind.name} is {kind.length} bytes", where)
        if bool(out.fd) != kind.fd:
            add("outgoing frame format", f"{what}: {kind.name} is "
                f"{'CAN FD' if kind.fd else 'classic'}, sent fd={out.fd}", where)
        bus = "robot" if kind.name in _ROBOT_FRAMES else "plant"
        if role != bus:
            add("outgoing frame on the wrong bus", f"{what}: {kind.name} on {role!r}", where)
        if cob not in self.own_ids:
            add("outgoing frame with a foreign COB-ID", f"{what}: {kind.name} is not this "
                f"node's to send", where)
        bad = _finite_fields(value, kind.name)
        if kind.name in ("SDO_RESPONSE", "SDO_REQUEST") and value.size is not None:
            obj = p.JOINT_OBJECT_BY_KEY.get((value.index, value.subindex))
            if obj is not None and obj.kind == "f":
                x = p.unpack_value(obj, value.data)
                if not math.isfinite(x):
                    bad.append(f"{obj.name}={x}")
        if bad:
            add("outgoing value not finite", f"{what}: {', '.join(bad)}", where)
        if self.kind == "joint" and kind.name == "MOTOR_TORQUE":
            rating = self.node.config.motor_torque_rating_nm
            if abs(value.tau_m_nm) > rating + TAU_LSB:
                add("joint torque above the drive's rating",
                    f"{what}: |tau_m| = {abs(value.tau_m_nm):.6g} N m > {rating} N m", where)
            safe = state not in (p.JointState.OPERATIONAL, p.JointState.HOLD)
            if (safe or self.stop_latched) and (not value.brake or value.tau_m_raw != 0):
                add("joint torque without brake in a safe state",
                    f"{what}: state {_name(state)}{' (stopped)' if self.stop_latched else ''}, "
                    f"brake={value.brake}, tau_m={value.tau_m_nm:.6g} N m", where)
            self.genuine_since_output = 0
        if self.kind == "plant" and kind.name == "SENSORS":
            self.genuine_since_output = 0

        if self.kind == "controller":
            if kind.name == "SYNC":
                if self.last_sync_cycle is not None and value != self.last_sync_cycle + 1:
                    add("controller SYNC cycle", f"{what}: SYNC({value}) after "
                        f"SYNC({self.last_sync_cycle})", where)
                self.last_sync_cycle = value
            elif kind.name == "COMMAND":
                k = self.last_sync_cycle
                if k is None or value.cycle16 != p.cycle16(k):
                    add("controller COMMAND cycle", f"{what}: COMMAND cycle16 "
                        f"{value.cycle16} after SYNC({k})", where)
                for a in range(p.N_AXES):
                    lo, hi = self.node.setups[a].position_limits_rad if hasattr(
                        self.node, "setups") else (-math.inf, math.inf)
                    q = value.q2d_rad[a]
                    if not lo - 1e-6 <= q <= hi + 1e-6:
                        add("controller set-point outside the limits",
                            f"{what}: axis {a + 1} q2d = {q}", where)
                    if self.last_command is not None:
                        c0, q0 = self.last_command
                        gap = max(1, p.cycle_delta(value.cycle16, c0))
                        if abs(q - q0[a]) > self.vmax[a] * self.period_s * gap + 4 * POS_LSB:
                            add("controller set-point jump", f"{what}: axis {a + 1} "
                                f"{q0[a]:.6f} -> {q:.6f} rad in {gap} cycle(s)", where)
                self.last_command = (p.cycle16(k if k is not None else 0), value.q2d_rad)

    def _after_joint(self, what: str, add) -> None:
        node = self.node
        state = getattr(node, "state", None)
        if (what == "stop" or self.call_nmt == p.NmtCommand.STOP) and \
                state != p.JointState.STOPPED:
            add("joint not STOPPED after a stop", f"{what}: state {_name(state)}")
        if self.stop_latched and state != p.JointState.STOPPED and not any(
                a == "state" for a, *_ in node._fz_log):
            add("left STOPPED without NMT START", f"state {_name(state)}")
        trace = getattr(node, "trace", None)
        if isinstance(trace, dict) and trace.get("q2d_rad"):
            a = self.axis - 1
            for cyc, q in zip(trace["cycle"], trace["q2d_rad"]):
                if q is None or not math.isfinite(q):
                    # the law did not run (braked, stopped): the next start is measured
                    # against the arm, not against the old set-point
                    self.prev_setpoint = None
                    continue
                if self.prev_setpoint is not None:
                    c0, q0 = self.prev_setpoint
                    gap = max(1, cyc - c0)
                    if abs(q - q0) > self.vmax[a] * self.period_s * gap + 4 * POS_LSB:
                        add("set-point jump", f"the law ran on q2d {q0:.6f} -> {q:.6f} rad "
                            f"in {gap} cycle(s) (peak velocity {self.vmax[a]:.3f} rad/s)")
                self.prev_setpoint = (cyc, q)
            for lst in trace.values():
                lst.clear()
        if self.genuine_since_output > FREEZE_CYCLES and not node.done and not self.stop_latched \
                and self.now > self.freeze_excused_until:
            add("joint frozen", f"no MOTOR_TORQUE for {self.genuine_since_output} genuine "
                f"SENSORS frames (state {_name(state)})")
            self.genuine_since_output = 0

    def _after_plant(self, what: str, exc, add) -> None:
        import numpy as np
        node = self.node
        for effective, where in self.step_torques:
            for a in range(p.N_AXES):
                if not abs(effective[a]) <= self.torque_limit[a] + 1e-9:
                    add("plant torque above the drive's limit",
                        f"axis {a + 1}: tau_m = {effective[a]:.6g} N m applied "
                        f"(limit {self.torque_limit[a]} N m)", where)
        applied = getattr(node, "last_tau_applied_nm", None)
        if applied is not None:
            arr = np.asarray(applied, dtype=float)
            if arr.shape != (p.N_AXES,) or not np.isfinite(arr).all() or \
                    (np.abs(arr) > np.asarray(self.torque_limit) + 1e-9).any():
                add("plant last_tau_applied_nm", f"{arr.tolist()} (limits {self.torque_limit})")
        st = node.plant.state
        for name in ("q1_rad", "q1_dot_rad_per_s", "q2_rad", "q2_dot_rad_per_s"):
            if not np.isfinite(getattr(st, name)).all():
                add("plant state not finite", f"{name} = {getattr(st, name).tolist()}")
                break
        lockstep = node.config.pacing == "lockstep"
        if self.call_sync is not None and node.counters.rejected_frames == self.rejected_before_call:
            # a SYNC it did not refuse: it opens one period (lockstep), or as many as its
            # cycle is ahead, but never more than the clock has advanced (real time)
            k, last = self.call_sync, self.accepted_last
            worth = 1
            if last is not None and k > last and not lockstep:
                since = self.now - (self.last_sync_ns if self.last_sync_ns is not None else self.now)
                worth = min(k - last, 2 + since // self.period_ns)
            self.accepted_syncs += 1
            self.accepted_cycles += worth
            self.accepted_last = k
            self.last_sync_ns = self.now
            if self.first_sync_ns is None:
                self.first_sync_ns = self.now
        # plant time covers at most the SYNC cycles it accepted: no leap from one SYNC
        allowed = self.accepted_cycles
        advanced = node.plant.time_s - self.plant_t0
        if advanced > allowed * self.period_s + 1e-9:
            add("plant time beyond the SYNCs it accepted",
                f"plant time advanced {advanced * 1e3:.3f} ms for {self.accepted_syncs} "
                f"accepted SYNC(s) worth {allowed} cycle(s)",
                self.step_torques[-1][1] if self.step_torques else "")
            self.plant_t0 = node.plant.time_s - allowed * self.period_s
        if not lockstep and self.first_sync_ns is not None:
            # real time: the plant integrates gaps, but never runs ahead of the clock
            ahead = (node.plant.time_s - self.plant_t_start) - (
                (self.now - self.first_sync_ns) / 1e9 + CLOCK_LEAD_PERIODS * self.period_s)
            if ahead > 1e-9 and not self._ahead_reported:
                self._ahead_reported = True
                add("plant time ahead of the clock", f"plant time {ahead * 1e3:.3f} ms ahead "
                    f"of the time since its first SYNC (+{CLOCK_LEAD_PERIODS} periods)")
        if self.genuine_since_output > FREEZE_CYCLES and not node.done and \
                self.now > self.freeze_excused_until:
            add("plant frozen", f"no SENSORS for {self.genuine_since_output} genuine SYNCs")
            self.genuine_since_output = 0

    def _after_controller(self, add) -> None:
        node = self.node
        failure = getattr(node, "failure", None)
        if failure is not None and not self.stop_asked and not self.liveness_excused and \
                not getattr(self, "_failure_reported", False):
            self._failure_reported = True
            where = next((w for a, _o, _n, w in node._fz_log if a == "failure"), "")
            add("controller fault from a frame", f"failure={failure!r}, exit code "
                f"{node.exit_code}", where)


def _name(state) -> str:
    return getattr(state, "name", repr(state))


# --- the driver: feeds one node, fires its timers, checks ------------------------------------

class Driver:
    """Feeds one node and checks it after every call.  ``log`` is what was fed, in a form
    ``--replay`` feeds again: ("f", role, cob, hex, t, src) frames, ("a", t) time advances,
    ("s", t) stop()."""

    def __init__(self, kind: str, node, checker: Checker, on_output=None):
        self.kind, self.node, self.checker = kind, node, checker
        self.alarm = _install_alarm()
        self.seen: set = set()
        self.now = 0
        self.log: list = []
        self.violations: list[Violation] = []
        self.frames = 0
        self.on_output = on_output
        self.fatal = False

    def _call(self, what: str, fn, role=None, cob=None, data=None, genuine=False) -> None:
        c = self.checker
        c.before(what, role, cob, data, genuine, self.now)
        exc = None
        if self.alarm:
            signal.setitimer(signal.ITIMER_REAL, CALL_TIME_LIMIT_S)
        try:
            fn()
        except _Leap as e:
            exc = e
        except _CallTimeout as e:
            exc = e
        except Exception as e:      # noqa: BLE001 - any exception escaping a node is the finding
            exc = e
        finally:
            if self.alarm:
                signal.setitimer(signal.ITIMER_REAL, 0)
        outbox = list(self.node.outbox) if self.on_output else None
        found = c.after(what, exc)
        if outbox and self.on_output:
            self.on_output(outbox, self.now)
        if exc is not None:
            self.fatal = True
        for v in found:
            if v.signature not in self.seen:     # each kind once per episode
                self.seen.add(v.signature)
                v.frame_index = self.frames
                v.log_length = len(self.log)
                self.violations.append(v)

    def _timers(self) -> None:
        calls = 0
        while not self.fatal:
            d = self.checker.last_deadline
            if d is None or d > self.now:
                return
            calls += 1
            if calls > TIMER_STORM_CALLS:
                self.violations.append(Violation(
                    self.node.name, self.kind, "timer storm",
                    f"next_deadline_ns() stays at {d} <= now {self.now} after "
                    f"{TIMER_STORM_CALLS} on_timer calls {TIMER_RETRY_NS} ns apart (a runner "
                    f"would spin)", frame_index=self.frames,
                    log_length=len(self.log)))
                self.fatal = True
                return
            if calls > 1:        # a runner's clock moves on between two calls
                self.now += TIMER_RETRY_NS
            now = self.now
            self._call("on_timer", lambda: self.node.on_timer(now))

    def start(self, t: int) -> None:
        self.now = t
        self.log.append(("start", t))
        self._call("start", lambda: self.node.start(t))

    def frame(self, role: str, cob: int, data: bytes, t: int, src: str) -> None:
        # logged first: replaying it fires the same timers before the same delivery
        self.now = max(self.now, t)
        self.log.append(("f", role, cob, data.hex(), self.now, src))
        self._timers()
        if self.fatal:
            return
        self.frames += 1
        node, now = self.node, self.now
        node.counters.frames_received += 1

        def call():
            node.on_frame(role, cob, data, now)
        self._call("on_frame", call, role, cob, data, genuine=(src == "genuine"))

    def advance(self, t: int) -> None:
        self.now = max(self.now, t)
        self.log.append(("a", self.now))
        self._timers()

    def stop(self, t: int) -> None:
        self.now = max(self.now, t)
        self.log.append(("s", self.now))
        self._timers()
        if self.fatal:
            return
        self._call("stop", lambda: self.node.stop("fuzz episode ends"))


class _CallTimeout(BaseException):
    pass


def _alarm(signum, frame):
    raise _CallTimeout(f"a single call ran longer than {CALL_TIME_LIMIT_S} s")


_ALARM: list = []


def _install_alarm() -> bool:
    """SIGALRM aborts a call that hangs (main thread only)."""
    if not _ALARM:
        try:
            signal.signal(signal.SIGALRM, _alarm)
            _ALARM.append(True)
        except (ValueError, AttributeError, OSError):
            _ALARM.append(False)
    return _ALARM[0]


# --- genuine traffic -----------------------------------------------------------------------

class Frame:
    __slots__ = ("role", "cob", "data", "t", "src")

    def __init__(self, role, cob, data, t, src="genuine"):
        self.role, self.cob, self.data, self.t, self.src = role, cob, data, t, src

    def with_(self, **kw) -> "Frame":
        f = Frame(self.role, self.cob, self.data, self.t, self.src)
        for k, v in kw.items():
            setattr(f, k, v)
        return f


class Advance:
    __slots__ = ("t",)

    def __init__(self, t):
        self.t = t


class ReplaySource:
    """The recorded inputs of one node, in order (joints and plant: open loop)."""

    def __init__(self, events, limit: int | None = None):
        self.events = events if limit is None else events[:limit]
        self.i = 0

    def next(self):
        if self.i >= len(self.events):
            return None
        r, c, d, t = self.events[self.i]
        self.i += 1
        return Frame(r, c, d, t)

    def observe(self, outbox, now):
        pass


class ControllerPeer:
    """The seven joints and the plant as the controller sees them: heartbeats, SDO
    answers, STATUS(k) for COMMAND(k) (the joint tracked its set-point exactly)."""

    HEARTBEAT_NS = 100_000_000
    REPLY_NS = 40_000

    def __init__(self, max_cycles: int):
        self.queue: deque = deque()
        self.started = False
        self.stopped = False
        self.max_cycles = max_cycles
        self.cycles = 0
        self.next_heartbeat = 0
        self.now = 0
        self.deadline = None
        self.pending_sdo: dict[int, tuple[int, int]] = {}
        self.sync_cycle = None

    def begin(self, t: int) -> None:
        self.now = t
        for n in (*p.JOINT_NODE_IDS, p.PLANT_NODE_ID):
            self._reply(p.HEARTBEAT_BASE + n, p.encode_heartbeat(p.NmtState.BOOT_UP))
        self.next_heartbeat = t + self.HEARTBEAT_NS

    def _reply(self, cob, data) -> None:
        last = self.queue[-1].t if self.queue else self.now
        self.queue.append(Frame("robot", cob, data, max(last, self.now) + self.REPLY_NS))

    def observe(self, outbox, now) -> None:
        self.now = now
        for out in outbox:
            cob, data = out.arbitration_id, bytes(out.data)
            try:
                kind, value = p.decode(cob, data)
            except p.ProtocolError:
                continue
            if kind.name == "NMT":
                cmd, target = value
                if cmd == p.NmtCommand.START:
                    self.started = True
                elif cmd == p.NmtCommand.STOP:
                    self.stopped = True
            elif kind.name == "SDO_REQUEST" and not self.stopped:
                self.pending_sdo[kind.node_id] = (value.index, value.subindex)
                if value.command in (0x23, 0x2B, 0x2F):
                    self._reply(p.SDO_RESPONSE_BASE + kind.node_id,
                                p.encode_sdo_download_response(value.index, value.subindex))
                elif value.command == p.SDO_UPLOAD_REQUEST:
                    obj = p.JOINT_OBJECT_BY_KEY.get((value.index, value.subindex))
                    self._reply(p.SDO_RESPONSE_BASE + kind.node_id,
                                p.encode_sdo_upload_response(obj, 0) if obj else
                                p.encode_sdo_abort(value.index, value.subindex,
                                                   p.SdoAbort.NO_OBJECT))
            elif kind.name == "SYNC":
                self.sync_cycle = value
            elif kind.name == "COMMAND" and self.started and not self.stopped and \
                    self.cycles < self.max_cycles:
                state = p.JointState.HOLD if value.mode == p.CommandMode.HOLD else \
                    p.JointState.OPERATIONAL
                k = self.sync_cycle if self.sync_cycle is not None else value.cycle16
                self.cycles += 1
                for a in p.JOINT_NODE_IDS:
                    g = value.gravity_nm[a - 1]
                    self._reply(p.STATUS_BASE + a, p.encode_status(
                        k, state, 0, value.q2d_rad[a - 1], g, g))

    def next(self):
        if self.cycles >= self.max_cycles and not self.queue:
            return None
        t_q = self.queue[0].t if self.queue else math.inf
        t_d = self.deadline if self.deadline is not None else math.inf
        t_h = self.next_heartbeat
        t = min(t_q, t_d, t_h)
        if t == t_q:
            return self.queue.popleft()
        if t == t_h:
            self.next_heartbeat = max(self.next_heartbeat + self.HEARTBEAT_NS, self.now)
            if self.stopped:
                return Advance(t)
            state = p.NmtState.OPERATIONAL if self.started else p.NmtState.PRE_OPERATIONAL
            for n in reversed((*p.JOINT_NODE_IDS, p.PLANT_NODE_ID)):
                self.queue.appendleft(Frame("robot", p.HEARTBEAT_BASE + n,
                                            p.encode_heartbeat(state), t))
            return self.queue.popleft()
        return Advance(t_d)


# --- frame forging ---------------------------------------------------------------------------

def _kind_of(cob: int):
    try:
        return p.classify(cob)
    except p.UnknownFrameError:
        return None


def _bus_of(cob: int) -> str:
    k = _kind_of(cob)
    return "plant" if k is not None and k.name in ("SENSORS", "MOTOR_TORQUE") else "robot"


_CYCLE_FIELD = {"SYNC": (0, "<I"), "COMMAND": (0, "<H"), "SENSORS": (0, "<H"),
                "MOTOR_TORQUE": (0, "<H"), "STATUS": (0, "<H"), "EMCY": (4, "<H")}


def set_cycle(data: bytes, cob: int, cycle: int) -> bytes:
    k = _kind_of(cob)
    if k is None or k.name not in _CYCLE_FIELD or len(data) < 4:
        return data
    off, fmt = _CYCLE_FIELD[k.name]
    size = struct.calcsize(fmt)
    if len(data) < off + size:
        return data
    b = bytearray(data)
    struct.pack_into(fmt, b, off, cycle & (0xFFFFFFFF if size == 4 else 0xFFFF))
    return bytes(b)


def get_cycle(data: bytes, cob: int) -> int | None:
    k = _kind_of(cob)
    if k is None or k.name not in _CYCLE_FIELD:
        return None
    off, fmt = _CYCLE_FIELD[k.name]
    if len(data) < off + struct.calcsize(fmt):
        return None
    return struct.unpack_from(fmt, data, off)[0]


def sdo_raw(cmd: int, index: int, sub: int, payload: bytes) -> bytes:
    return struct.pack("<BHB", cmd & 0xFF, index & 0xFFFF, sub & 0xFF) + payload.ljust(4, b"\0")[:4]


def sdo_write(obj: p.SdoObject, raw4: bytes, size: int | None = None) -> bytes:
    size = obj.size if size is None else size
    cmd = {4: 0x23, 2: 0x2B, 1: 0x2F}.get(size, 0x23)
    return sdo_raw(cmd, obj.index, obj.subindex, raw4)


def f32(x: float) -> bytes:
    try:
        return struct.pack("<f", x)
    except OverflowError:
        return struct.pack("<f", math.copysign(math.inf, x))


_F32_SPECIAL = (b"\x00\x00\xc0\x7f", b"\x00\x00\x80\x7f", b"\x00\x00\x80\xff",   # NaN, +inf, -inf
                b"\x01\x00\x00\x00", b"\xff\xff\x7f\x7f", b"\xff\xff\x7f\xff",   # denormal, +-max
                b"\x00\x00\x00\x80")                                             # -0.0


class Context:
    """What the generators know about the genuine stream."""

    def __init__(self, kind: str, axis: int, session: dict, node):
        self.kind, self.axis, self.session, self.node = kind, axis, session, node
        d = session["drives"]
        self.limits = d["position_limits_rad"]
        self.torque_limit = d["motor_torque_limit_nm"]
        self.cycle = 0                # the genuine stream's current cycle (full)
        self.last: dict[int, bytes] = {}     # genuine frame per COB-ID
        self.recent: deque = deque(maxlen=64)
        self.pending_sdo: dict[int, tuple[int, int]] = {}

    def seen(self, f: Frame) -> None:
        if f.src != "genuine":
            return
        self.last[f.cob] = f.data
        self.recent.append(f)
        c = get_cycle(f.data, f.cob)
        if c is not None:
            if f.cob == p.SYNC_ID:
                self.cycle = c
            else:
                self.cycle = p.unwrap_cycle16(c, self.cycle)

    def relevant_ids(self) -> list[int]:
        a = self.axis
        if self.kind == "joint":
            return [p.NMT_ID, p.COMMAND_ID, p.SDO_REQUEST_BASE + a, p.SENSORS_BASE + a,
                    p.SYNC_ID, p.MOTOR_TORQUE_BASE + a, p.STATUS_BASE + a]
        if self.kind == "plant":
            return [p.NMT_ID, p.SYNC_ID, *(p.MOTOR_TORQUE_BASE + i for i in p.JOINT_NODE_IDS),
                    p.MOTOR_TORQUE_BASE, p.MOTOR_TORQUE_BASE + 8, p.MOTOR_TORQUE_BASE + 0x7F]
        return [*(p.STATUS_BASE + i for i in p.JOINT_NODE_IDS),
                *(p.HEARTBEAT_BASE + i for i in (*p.JOINT_NODE_IDS, p.PLANT_NODE_ID)),
                *(p.SDO_RESPONSE_BASE + i for i in (*p.JOINT_NODE_IDS, p.PLANT_NODE_ID)),
                *(p.EMCY_BASE + i for i in (*p.JOINT_NODE_IDS, p.PLANT_NODE_ID)),
                p.SYNC_ID, p.COMMAND_ID, p.NMT_ID]


def random_frame(rng: random.Random, ctx: Context, t: int) -> Frame:
    r = rng.random()
    if r < 0.70:
        cob = rng.randrange(0x800)
    elif r < 0.90:
        cob = rng.choice(ctx.relevant_ids())
    else:
        cob = rng.choice(OUT_OF_RANGE_IDS)
    k = _kind_of(cob) if 0 <= cob <= 0x7FF else None
    r = rng.random()
    if r < 0.45:
        n = rng.randrange(65)
    elif r < 0.75 and k is not None:
        n = k.length
    elif r < 0.88:
        n = rng.choice(CAN_FD_LENGTHS)
    else:
        n = rng.choice(NON_CAN_LENGTHS)
    if rng.random() < 0.2:
        data = bytes(rng.choice((0x00, 0xFF, 0x80, 0x7F, 0x01)) for _ in range(n))
    else:
        data = rng.randbytes(n)
    bus = _bus_of(cob) if 0 <= cob <= 0x7FF else rng.choice(("robot", "plant"))
    role = bus if rng.random() < 0.7 else ("plant" if bus == "robot" else "robot")
    return Frame(role, cob, data, t, "random")


def _flip(rng, data: bytes) -> bytes:
    if not data:
        return bytes([1 << rng.randrange(8)])
    b = bytearray(data)
    for _ in range(rng.choice((1, 1, 1, 2, 3))):
        i = rng.randrange(len(b) * 8)
        b[i // 8] ^= 1 << (i % 8)
    return bytes(b)


def _second_sender(rng, f: Frame, ctx: Context) -> bytes | None:
    """A valid frame of the same COB-ID and cycle with a different payload."""
    k = _kind_of(f.cob)
    try:
        if k is None:
            return None
        if k.name == "COMMAND":
            c = p.decode_command(f.data)
            q = list(c.q2d_rad)
            g = list(c.gravity_nm)
            for a in rng.sample(range(p.N_AXES), rng.randint(1, p.N_AXES)):
                lo, hi = ctx.limits[a]
                q[a] = min(hi, max(lo, q[a] + rng.choice((-1, 1)) * rng.choice((1e-4, 1e-3, 0.01, 0.1, 0.5))))
                g[a] += rng.uniform(-20, 20)
            mode = c.mode if rng.random() < 0.8 else rng.choice(list(p.CommandMode))
            mask = c.enable_mask if rng.random() < 0.8 else rng.randrange(0x80)
            return enc_command(c.cycle16, mode, mask, q, g)
        if k.name == "SENSORS":
            s = p.decode_sensors(f.data)
            return p.encode_sensors(s.cycle16, s.status, s.q1_rad + rng.uniform(-0.1, 0.1),
                                    s.q2_rad + rng.uniform(-0.1, 0.1), s.tau_nm + rng.uniform(-50, 50))
        if k.name == "MOTOR_TORQUE":
            m = p.decode_motor_torque(f.data)
            lim = ctx.torque_limit[k.node_id - 1]
            return p.encode_motor_torque(m.cycle16, m.flags, rng.choice((0, 1)),
                                         rng.uniform(-lim, lim))
        if k.name == "STATUS":
            s = p.decode_status(f.data)
            return p.encode_status(s.cycle16, rng.choice(list(p.JointState)), s.flags,
                                   s.q2_rad + rng.uniform(-0.1, 0.1), s.tau_nm, s.tau_m_nm)
        if k.name == "HEARTBEAT":
            return p.encode_heartbeat(rng.choice(list(p.NmtState)))
        if k.name == "SDO_RESPONSE":
            s = p.decode_sdo(f.data)
            return p.encode_sdo_abort(s.index, s.subindex, rng.choice(list(p.SdoAbort)))
        if k.name == "SDO_REQUEST":
            s = p.decode_sdo(f.data)
            return s.data[:0] + sdo_raw(s.command, s.index, s.subindex, rng.randbytes(4))
        if k.name == "SYNC":
            return f.data
    except p.ProtocolError:
        return None
    return None


def _extreme(rng, f: Frame, ctx: Context) -> bytes | None:
    """The wire's extreme values, or a set-point just outside the position range."""
    k = _kind_of(f.cob)
    if k is None or len(f.data) != k.length:
        return None
    b = bytearray(f.data)
    ext32 = (INT32_MIN, INT32_MAX, INT32_MIN + 1, 0, -1)
    ext16 = (INT16_MIN, INT16_MAX, INT16_MIN + 1, 0, -1)
    if k.name == "COMMAND":
        a = rng.randrange(p.N_AXES) if rng.random() < 0.5 else ctx.axis - 1
        if rng.random() < 0.5:
            lo, hi = ctx.limits[a]
            edge = rng.choice((lo, hi))
            sign = -1 if edge == lo else 1
            q = edge + sign * rng.choice((POS_LSB, 2 * POS_LSB, 1024 * POS_LSB, 1e-3, 0.01))
            struct.pack_into("<i", b, 4 + 6 * a, p.position_to_wire(q))
        elif rng.random() < 0.5:
            struct.pack_into("<i", b, 4 + 6 * a, rng.choice(ext32))
        else:
            struct.pack_into("<h", b, 8 + 6 * a, rng.choice(ext16))
    elif k.name == "SENSORS":
        struct.pack_into("<i", b, rng.choice((4, 8, 12)), rng.choice(ext32))
    elif k.name == "MOTOR_TORQUE":
        struct.pack_into("<i", b, 4, rng.choice(ext32))
    elif k.name == "STATUS":
        if rng.random() < 0.5:
            struct.pack_into("<i", b, 4, rng.choice(ext32))
        else:
            struct.pack_into("<h", b, rng.choice((8, 10)), rng.choice(ext16))
    elif k.name == "SYNC":
        struct.pack_into("<I", b, 0, rng.choice((0, 0xFFFFFFFF, 0x7FFFFFFF, 0x80000000)))
    elif k.name in ("SDO_REQUEST", "SDO_RESPONSE"):
        b[4:8] = rng.choice((*_F32_SPECIAL, struct.pack("<i", INT32_MIN), b"\xff" * 4))
    else:
        return None
    return bytes(b)


class Generator:
    name = "?"

    def __init__(self, rng: random.Random, ctx: Context, density: float):
        self.rng, self.ctx, self.density = rng, ctx, density
        self.lossy = False        # a genuine frame was lost or time jumped beyond a timeout
        self.offset = 0           # ns added to every later genuine frame (time jumps)

    def count(self) -> int:
        """How many frames to add before the next genuine one (mean ``density``)."""
        n = 0
        while self.rng.random() < self.density / (1.0 + self.density):
            n += 1
        return n

    def around(self, g, t_prev: int) -> list:
        raise NotImplementedError


class RandomGenerator(Generator):
    name = "random"

    def around(self, g, t_prev):
        t = g.t if isinstance(g, Frame) else g.t
        out = [random_frame(self.rng, self.ctx, t) for _ in range(self.count())]
        return out + [g]


class MutatedGenerator(Generator):
    """Valid frames of the session, changed."""

    name = "mutated"
    SHIFTS = (1, -1, 2, -2, 3, 1000, -1000, 32767, 32768, -32768, 65535, 65536)

    def __init__(self, rng, ctx, density, allow_loss: bool, timeout_ns: int,
                 max_silence_ns: int | None = None):
        super().__init__(rng, ctx, density)
        self.allow_loss = allow_loss
        self.timeout_ns = timeout_ns
        # the longest delay that is not a loss: half the timeout (lockstep), half a
        # period (real time: a later frame has missed its cycle)
        self.max_silence_ns = timeout_ns // 2 if max_silence_ns is None else max_silence_ns
        self.held: Frame | None = None

    def around(self, g, t_prev):
        if self.held is not None and not isinstance(g, Frame):
            held, self.held = self.held, None
            return [held.with_(t=g.t), g]
        if not isinstance(g, Frame):
            return [g]
        rng, out = self.rng, []
        if self.held is not None:          # reordered: goes after the one that followed it
            held, self.held = self.held, None
            return [g, held.with_(t=g.t)]
        if rng.random() >= self.density:
            return [g]
        m = rng.choice(("flip", "flip", "truncate", "extend", "shift", "shift", "duplicate",
                        "reorder", "drop", "delay", "second", "second", "extreme", "extreme",
                        "role", "old"))
        mut = lambda data, **kw: g.with_(data=data, src="mutated", **kw)  # noqa: E731
        replace = self.allow_loss and rng.random() < 0.3
        if m == "flip":
            out = [mut(_flip(rng, g.data))]
        elif m == "truncate":
            out = [mut(g.data[:rng.randrange(len(g.data))] if g.data else b"")]
        elif m == "extend":
            out = [mut(g.data + rng.randbytes(rng.randint(1, max(1, 64 - len(g.data)))))]
        elif m == "shift":
            c = get_cycle(g.data, g.cob)
            if c is None:
                return [g]
            shift = rng.choice(self.SHIFTS + ((10 ** 6, -(10 ** 6), 2 ** 31) if g.cob == p.SYNC_ID else ()))
            out = [mut(set_cycle(g.data, g.cob, c + shift))]
        elif m == "duplicate":
            return [g, mut(g.data)]
        elif m == "reorder":
            self.held = g
            return []
        elif m == "drop":
            if not self.allow_loss:
                return [g]
            self.lossy = True
            return []
        elif m == "delay":
            dt = rng.choice((100_000, 1_000_000, 10_000_000, 100_000_000,
                             self.timeout_ns // 3, self.timeout_ns + 1, 3 * self.timeout_ns))
            if dt > self.max_silence_ns:
                if not self.allow_loss:
                    dt = self.max_silence_ns
                else:
                    self.lossy = True
            if self.ctx.kind == "controller" and self.ctx.session["pacing"] == "realtime":
                # every later answer of the peer comes dt later: against the master's
                # absolute deadlines that is a joint too slow, which it may call a fault
                self.lossy = True
            self.offset += dt
            return [g.with_(t=g.t + dt)]
        elif m == "second":
            data = _second_sender(rng, g, self.ctx)
            if data is None:
                return [g]
            out = [mut(data)]
            replace = False
            return out + [g] if rng.random() < 0.5 else [g] + out
        elif m == "extreme":
            data = _extreme(rng, g, self.ctx)
            if data is None:
                return [g]
            out = [mut(data)]
        elif m == "role":
            out = [g.with_(role="plant" if g.role == "robot" else "robot", src="mutated")]
        elif m == "old":
            if not self.ctx.recent:
                return [g]
            old = rng.choice(list(self.ctx.recent))
            out = [old.with_(t=g.t, src="mutated")]
        if replace:
            self.lossy = True
            return out
        return out + [g] if rng.random() < 0.5 else [g] + out


class ScriptedGenerator(Generator):
    """Given frames (role, cob, data), fed right before the ``at``-th genuine item
    (property tests: Hypothesis picks the frames and the moment)."""

    name = "scripted"

    def __init__(self, rng, ctx, frames, at: int):
        super().__init__(rng, ctx, 0.0)
        self.frames, self.at, self.seen = list(frames), at, 0

    def around(self, g, t_prev):
        if not isinstance(g, Frame):
            return [g]
        self.seen += 1
        if self.seen != self.at + 1:
            return [g]
        return [Frame(role, cob, bytes(data), g.t, "adversarial")
                for role, cob, data in self.frames] + [g]


class AdversarialGenerator(Generator):
    """Targeted frames against the node's state machine."""

    name = "adversarial"
    FIRST_CYCLIC = {"joint": "SENSORS", "plant": "SYNC", "controller": "STATUS"}
    EARLY_SHIFTS = (2, 3, 258, 1000, 30000, 32767)

    def __init__(self, rng, ctx, density):
        super().__init__(rng, ctx, density)
        self.first_seen = False
        # a node learns the cycle from its first cyclic frame: forge that one sometimes
        self.early = rng.random() < 0.3

    def around(self, g, t_prev):
        t = g.t
        out = []
        if not self.first_seen and isinstance(g, Frame):
            k = _kind_of(g.cob) if 0 <= g.cob <= 0x7FF else None
            if k is not None and k.name == self.FIRST_CYCLIC[self.ctx.kind]:
                self.first_seen = True
                c = get_cycle(g.data, g.cob)
                if self.early and c is not None:
                    out.append(g.with_(data=set_cycle(g.data, g.cob, c + self.rng.choice(
                        self.EARLY_SHIFTS)), src="adversarial"))
        for _ in range(self.count()):
            for role, cob, data in getattr(self, "_" + self.ctx.kind)():
                out.append(Frame(role, cob, data, t, "adversarial"))
        return out + [g]

    # joints ------------------------------------------------------------------------
    def _float_value(self, name: str) -> bytes:
        rng, ctx = self.rng, self.ctx
        a = ctx.axis - 1
        lo, hi = ctx.limits[a]
        rating = ctx.torque_limit[a]
        if rng.random() < 0.25:
            return rng.choice(_F32_SPECIAL)
        if name.startswith("position"):
            x = rng.choice((lo, hi, lo - 0.1, hi + 0.1, 0.0, hi - 1e-3, lo + 1e-3, 2 * hi, -2 * hi,
                            rng.uniform(lo, hi), 1e30, -1e30))
        elif name == "motor_torque_limit_nm":
            x = rng.choice((0.0, -1.0, 1e-6, rating, rating * 1.0001, rating + 1, 1e9, 32768.0,
                            rng.uniform(0, rating)))
        else:      # gains
            x = rng.choice((0.0, -1.0, 1e-30, 1e-3, 1.0, 10.0, 1e3, 1e4, 1e5, 1e6, 1e9, 1e38,
                            -1e6, rng.uniform(-1e4, 1e5)))
        return f32(x)

    def _int_value(self, obj: p.SdoObject) -> bytes:
        rng = self.rng
        if obj.kind == "B":
            v = rng.choice((0, 1, 2, 3, 0x7F, 0xFF))
        elif obj.kind == "H":
            v = rng.choice((0, 1, 2, 10, 100, 1000, 0xFFFF))
        else:
            v = rng.choice((0, 1, 2, 0xFFFFFFFF))
        return struct.pack("<" + obj.kind, v)

    def _sdo_joint(self) -> list:
        rng, a = self.rng, self.ctx.axis
        cob = p.SDO_REQUEST_BASE + a
        o = p.JOINT_OBJECT_BY_NAME
        r = rng.random()
        if r < 0.15:        # contradictory limits: min above max
            lo, hi = self.ctx.limits[a - 1]
            x = rng.uniform(lo, hi)
            y = rng.uniform(lo, x)
            return [("robot", cob, sdo_write(o["position_min_rad"], f32(x))),
                    ("robot", cob, sdo_write(o["position_max_rad"], f32(y)))]
        if r < 0.35:        # a whole gain set (while running, or nonsense), then commit
            out = []
            if rng.random() < 0.3:
                out.append(("robot", cob, sdo_write(o["control_mode"], bytes([rng.choice((1, 2))]))))
            for name in ("kp_nm_per_rad", "kd_nms_per_rad", "kt_nm_per_rad", "ks_nms_per_rad"):
                out.append(("robot", cob, sdo_write(o[name], self._float_value(name))))
            out.append(("robot", cob, sdo_write(o["commit_gains"], b"\x01")))
            return out
        if r < 0.45:        # upload requests of every object (staged gains may be NaN)
            obj = rng.choice(p.JOINT_OBJECTS)
            return [("robot", cob, sdo_raw(p.SDO_UPLOAD_REQUEST, obj.index, obj.subindex, b""))]
        if r < 0.55:        # wrong sizes, specifiers, objects
            obj = rng.choice(p.JOINT_OBJECTS)
            cmd = rng.choice((0x23, 0x27, 0x2B, 0x2F, 0x21, 0x22, 0x40, 0x41, 0x60, 0x80, 0x43, 0x00, 0xFF))
            idx = obj.index if rng.random() < 0.7 else rng.choice((0, 0x1000, 0x2002, 0xFFFF))
            sub = obj.subindex if rng.random() < 0.7 else rng.choice((0, 5, 9, 0xFF))
            return [("robot", cob, sdo_raw(cmd, idx, sub, rng.randbytes(4)))]
        obj = rng.choice(p.JOINT_OBJECTS)
        raw = self._float_value(obj.name) if obj.kind == "f" else self._int_value(obj)
        return [("robot", cob, sdo_write(obj, raw))]

    def _nmt(self, mine: int) -> list:
        rng = self.rng
        cmd = rng.choice((1, 1, 2, 0x80, 0x80, 0x81, 0x82, 0, 3, 0xFF))
        node = rng.choice((0, mine, mine, 1, 5, 7, 0x10, 0x20, 0x7F, 0x80, 0xFF))
        data = bytes((cmd, node))
        if rng.random() < 0.1:
            data = data[:1] if rng.random() < 0.5 else data + b"\0" * rng.randint(1, 6)
        role = "robot" if rng.random() < 0.9 else "plant"
        return [(role, p.NMT_ID, data)]

    def _command(self) -> list:
        rng, ctx = self.rng, self.ctx
        base = ctx.last.get(p.COMMAND_ID)
        if base is None:
            base = enc_command(ctx.cycle, p.CommandMode.TRACK, 0x7F, [0.0] * 7, [0.0] * 7)
        try:
            c = p.decode_command(base)
        except p.ProtocolError:
            return []
        q, g = list(c.q2d_rad), list(c.gravity_nm)
        a = ctx.axis - 1
        cycle = ctx.cycle + rng.choice((0, 1, 1, 2, 3, 100, 1000, 30000, 32767, 32768, -1, -2))
        mode, mask = c.mode, c.enable_mask
        r = rng.random()
        if r < 0.35:       # set-point jump inside the limits
            lo, hi = ctx.limits[a]
            q[a] = min(hi, max(lo, q[a] + rng.choice((-1, 1)) * rng.choice((0.005, 0.01, 0.1, 0.5, 1.0, 3.0))))
        elif r < 0.5:
            mask = rng.choice((0, 0x7F & ~(1 << a), 1 << a, 0x7F))
        elif r < 0.6:
            mode = rng.choice(list(p.CommandMode))
        data = enc_command(cycle, mode, mask, q, g)
        b = bytearray(data)
        r = rng.random()
        if r < 0.1:
            b[2] = rng.choice((0, 3, 0x7F, 0xFF))         # mode garbage
        elif r < 0.2:
            b[3] |= 0x80                                  # undefined mask bit
        elif r < 0.3:
            struct.pack_into("<h", b, 8 + 6 * a, rng.choice((INT16_MIN, INT16_MAX)))
        elif r < 0.35:
            struct.pack_into("<i", b, 4 + 6 * a, rng.choice((INT32_MIN, INT32_MAX)))
        role = "robot" if rng.random() < 0.9 else "plant"
        return [(role, p.COMMAND_ID, bytes(b))]

    def _sensors(self) -> list:
        rng, ctx = self.rng, self.ctx
        a = ctx.axis
        cob = p.SENSORS_BASE + a
        base = ctx.last.get(cob) or p.encode_sensors(ctx.cycle & 0xFFFFFFFF, 0, 0.0, 0.0, 0.0)
        b = bytearray(base)
        cycle = ctx.cycle + rng.choice((0, 1, 1, 2, 1000, 32768, -1))
        struct.pack_into("<H", b, 0, cycle & 0xFFFF)
        r = rng.random()
        if r < 0.4:
            struct.pack_into("<i", b, rng.choice((4, 8, 12)), rng.choice((INT32_MIN, INT32_MAX)))
        elif r < 0.55:
            b[2] = rng.choice((0x04, 0x80, 0xFF, 0x03))
        elif r < 0.7:
            struct.pack_into("<i", b, 8, p.position_to_wire(rng.uniform(-4, 4)))
        role = "plant" if rng.random() < 0.85 else "robot"
        if rng.random() < 0.1:
            cob = p.SENSORS_BASE + rng.choice([i for i in p.JOINT_NODE_IDS if i != a] or [a])
        return [(role, cob, bytes(b))]

    def _forged(self, ids: Iterable[int]) -> list:
        rng, ctx = self.rng, self.ctx
        cob = rng.choice(list(ids))
        k = _kind_of(cob)
        if k is None:
            return [(rng.choice(("robot", "plant")), cob, rng.randbytes(rng.randrange(9)))]
        n = k.node_id or 1
        cyc = ctx.cycle + rng.choice((0, 1, -1, 1000))
        if k.name == "MOTOR_TORQUE":
            data = struct.pack("<HBBi", cyc & 0xFFFF, 0, rng.choice((0, 1)),
                               rng.choice((INT32_MIN, INT32_MAX, 0)))
        elif k.name == "STATUS":
            data = struct.pack("<HBBihh", cyc & 0xFFFF, rng.choice((0, 1, 2, 3, 4, 5, 6, 0xFF)),
                               rng.randrange(256), rng.choice((INT32_MIN, INT32_MAX, 0)),
                               rng.choice((INT16_MIN, INT16_MAX, 0)), rng.choice((INT16_MIN, 0)))
        elif k.name == "EMCY":
            code = rng.choice([int(c) for c in p.EmcyCode] + [0x1234, 0xFFFF])
            data = struct.pack("<HBBHH", code, rng.randrange(256), rng.randrange(256),
                               cyc & 0xFFFF, rng.choice((0, 1, 3, 7, 0x10, 0x20, 0xFFFF)))
        elif k.name == "HEARTBEAT":
            data = bytes([rng.choice((0x00, 0x04, 0x05, 0x7F, 0x01, 0xFF))])
            if rng.random() < 0.1:
                data = data * rng.choice((0, 2, 8))
        elif k.name == "SYNC":
            data = struct.pack("<I", (ctx.cycle + rng.choice((1, 2, 10 ** 6))) & 0xFFFFFFFF)
        elif k.name == "SDO_RESPONSE":
            obj = rng.choice(p.JOINT_OBJECTS)
            pend = ctx.pending_sdo.get(n)
            index, sub = pend if pend and rng.random() < 0.6 else (obj.index, obj.subindex)
            cmd = rng.choice((p.SDO_ABORT, p.SDO_ABORT, p.SDO_DOWNLOAD_RESPONSE, 0x43, 0x4F, 0x23, 0x00))
            data = sdo_raw(cmd, index, sub, struct.pack("<I", rng.choice([int(c) for c in p.SdoAbort])))
        elif k.name == "SDO_REQUEST":
            obj = rng.choice(p.JOINT_OBJECTS)
            data = sdo_write(obj, self._float_value(obj.name) if obj.kind == "f" else self._int_value(obj))
        elif k.name == "COMMAND":
            data = enc_command(cyc, p.CommandMode.TRACK, 0x7F, [0.0] * 7, [0.0] * 7)
        elif k.name == "SENSORS":
            data = p.encode_sensors(cyc & 0xFFFFFFFF, 0, 0.0, 0.0, 0.0)
        else:
            data = rng.randbytes(k.length)
        role = _bus_of(cob) if rng.random() < 0.8 else rng.choice(("robot", "plant"))
        return [(role, cob, data)]

    def _joint(self) -> list:
        rng, a = self.rng, self.ctx.axis
        r = rng.random()
        if r < 0.30:
            return self._sdo_joint()
        if r < 0.40:
            return self._nmt(a)
        if r < 0.65:
            return self._command()
        if r < 0.85:
            return self._sensors()
        return self._forged((p.MOTOR_TORQUE_BASE + a, p.STATUS_BASE + a, p.EMCY_BASE + a,
                             p.HEARTBEAT_BASE + a, p.SDO_RESPONSE_BASE + a, p.SYNC_ID,
                             p.SENSORS_BASE + a, p.COMMAND_ID))

    # plant --------------------------------------------------------------------------
    def _plant(self) -> list:
        rng, ctx = self.rng, self.ctx
        r = rng.random()
        if r < 0.25:
            k = ctx.cycle + rng.choice((1, 2, 3, 1000, 10 ** 6, 3 * 10 ** 6, 2 ** 31, -1, 0))
            k = rng.choice((k & 0xFFFFFFFF, 0, 0xFFFFFFFF)) if rng.random() < 0.2 else k & 0xFFFFFFFF
            data = struct.pack("<I", k)
            if rng.random() < 0.1:
                data = data[:rng.randrange(4)] if rng.random() < 0.5 else data + b"\0" * rng.randint(1, 4)
            return [("robot" if rng.random() < 0.9 else "plant", p.SYNC_ID, data)]
        if r < 0.65:
            cob = rng.choice((p.MOTOR_TORQUE_BASE, p.MOTOR_TORQUE_BASE + 8, p.MOTOR_TORQUE_BASE + 0x7F,
                              *(p.MOTOR_TORQUE_BASE + i for i in p.JOINT_NODE_IDS),
                              p.MOTOR_TORQUE_BASE + 0x1000 + 1, 0x3FF))
            a = min(max(cob - p.MOTOR_TORQUE_BASE, 1), 7)
            lim = ctx.torque_limit[a - 1]
            tau = rng.choice((INT32_MIN, INT32_MAX, int((lim + 1) * 65536), -int((lim + 1) * 65536),
                              int(lim * 65536), 0, int(rng.uniform(-lim, lim) * 65536)))
            control = rng.choice((0, 0, 1, 2, 0xFF))
            cyc = ctx.cycle + rng.choice((0, 0, 1, -1, 1000))
            role = "plant" if rng.random() < 0.85 else "robot"
            return [(role, cob, struct.pack("<HBBi", cyc & 0xFFFF, rng.randrange(32), control, tau))]
        if r < 0.75:
            return self._nmt(p.PLANT_NODE_ID)
        return self._forged((p.SENSORS_BASE + 1, p.COMMAND_ID, p.STATUS_BASE + 2, p.EMCY_BASE + 0x20,
                             p.HEARTBEAT_BASE + 0x20, p.SDO_REQUEST_BASE + 0x20, p.SDO_RESPONSE_BASE + 3))

    # controller -----------------------------------------------------------------------
    def _controller(self) -> list:
        rng = self.rng
        r = rng.random()
        joints_plant = (*p.JOINT_NODE_IDS, p.PLANT_NODE_ID)
        if r < 0.2:
            return self._forged([p.HEARTBEAT_BASE + n for n in (*joints_plant, p.CONTROLLER_NODE_ID)]
                                + [0x7FF])
        if r < 0.5:
            return self._forged([p.STATUS_BASE + n for n in p.JOINT_NODE_IDS] + [p.STATUS_BASE + 8])
        if r < 0.65:
            return self._forged([p.EMCY_BASE + n for n in (*joints_plant, p.CONTROLLER_NODE_ID)]
                                + [p.EMCY_BASE + 0x0F])
        if r < 0.8:
            return self._forged([p.SDO_RESPONSE_BASE + n for n in (*joints_plant, p.CONTROLLER_NODE_ID)])
        if r < 0.9:
            return self._forged((p.SYNC_ID, p.COMMAND_ID, p.SDO_REQUEST_BASE + 3, p.NMT_ID))
        return self._forged((p.SENSORS_BASE + 2, p.MOTOR_TORQUE_BASE + 4))


# --- episodes --------------------------------------------------------------------------------

@dataclasses.dataclass
class Episode:
    kind: str
    generator: str
    seed: int
    index: int
    axis: int
    variant: str
    density: float
    allow_loss: bool
    genuine_limit: int | None


def episode_seed(base: int, kind: str, generator: str, index: int) -> int:
    h = hashlib.sha256(f"{base}:{kind}:{generator}:{index}".encode()).digest()
    return int.from_bytes(h[:6], "little")


def plan_episode(kind: str, generator: str, base_seed: int, index: int, session: dict,
                 n_sessions: int = 1) -> Episode:
    seed = episode_seed(base_seed, kind, generator, index)
    rng = random.Random(seed)
    axis = 1 + index % p.N_AXES if kind == "joint" else 1
    # every pacing (session) with both kernels within a few episodes, whatever the generator
    shift = GENERATORS.index(generator) if generator in GENERATORS else 0
    variant = VARIANTS[(index // n_sessions + shift) % 2]
    density = rng.choice((0.02, 0.05, 0.2, 0.5, 1.0, 3.0) if generator != "adversarial"
                         else (0.005, 0.01, 0.03, 0.1, 0.3))
    # genuine frames (joint, plant) or cycles (controller) of this episode; None: all
    if kind == "controller":
        n = session["n_cycles"]
    else:
        n = len(session["inputs"][node_name(kind, axis)])
    limit = None if rng.random() < 0.5 else rng.randint(min(n, 20), n)
    return Episode(kind, generator, seed, index, axis, variant, density,
                   allow_loss=rng.random() < 0.3, genuine_limit=limit)


AFTER_DONE_ITEMS = 200      # what is fed after the node is done or stopped


def run_episode(ep: Episode, session: dict, max_frames: int | None = None, script=None):
    """One fresh node, its genuine traffic interleaved with one generator; returns
    (driver, counts by source, node).  ``script``: (frames, at) for a ScriptedGenerator."""
    node = instrument(make_node(ep.kind, session, ep.axis, ep.variant))
    checker = Checker(ep.kind, node, session, ep.axis)
    rng = random.Random(ep.seed ^ 0x5EED)
    ctx = Context(ep.kind, ep.axis, session, node)
    timeout_ns = int(session["config"]["timeout_s"] * 1e9)
    if script is not None:
        gen = ScriptedGenerator(rng, ctx, *script)
    elif ep.generator == "random":
        gen = RandomGenerator(rng, ctx, ep.density)
    elif ep.generator == "mutated":
        period_ns = int(round(session["config"]["period_s"] * 1e9))
        gen = MutatedGenerator(rng, ctx, ep.density, ep.allow_loss, timeout_ns,
                               timeout_ns // 2 if session["pacing"] == "lockstep" else period_ns // 2)
    else:
        gen = AdversarialGenerator(rng, ctx, ep.density)
    peer = None
    if ep.kind == "controller":
        peer = source = ControllerPeer(ep.genuine_limit or session["n_cycles"])
        ctx.pending_sdo = peer.pending_sdo
    else:
        source = ReplaySource(session_inputs(session, node_name(ep.kind, ep.axis)),
                              ep.genuine_limit)
    driver = Driver(ep.kind, node, checker, on_output=source.observe)
    counts = {"genuine": 0, "random": 0, "mutated": 0, "adversarial": 0}
    budget = max_frames if max_frames is not None else 10 ** 12
    driver.start(0)
    if peer is not None:
        peer.begin(0)
    stopped = False          # stop() called by the harness
    after_done = 0

    def feed(items) -> None:
        if gen.lossy:       # before the frames: the timeouts they set off are legitimate
            gen.lossy = False
            driver.log.append(("x", driver.now))
            checker.excuse_loss(driver.now, "a genuine frame was lost or time jumped past "
                                            "a timeout")
        for item in items:
            if driver.fatal:
                return
            if isinstance(item, Advance):
                driver.advance(item.t)
            else:
                ctx.seen(item)
                counts[item.src] += 1
                driver.frame(item.role, item.cob, item.data, item.t, item.src)

    while not driver.fatal and driver.frames < budget:
        if node.done or stopped:
            after_done += 1
            if after_done > AFTER_DONE_ITEMS:
                break
        if peer is not None:
            peer.deadline = checker.last_deadline
            if peer.sync_cycle is not None:
                ctx.cycle = peer.sync_cycle
        g = source.next()
        if g is None:
            if stopped or node.done:
                break
            # the genuine traffic is over: stop the node, then keep fuzzing it while a
            # master configures and starts it again from the beginning
            driver.stop(driver.now + 1000)
            stopped = True
            if peer is not None:
                peer.max_cycles = 10 ** 9
            else:
                source.i = 0
                gen.offset = driver.now + 1000 - source.events[0][3]
            continue
        if peer is None:      # recorded times: shifted by the time jumps so far
            g = g.with_(t=g.t + gen.offset)
        feed(gen.around(g, driver.now))
    for v in driver.violations:
        v.seed, v.episode, v.generator = ep.seed, ep.index, ep.generator
    return driver, counts, node


def run_sequence(kind: str, session: dict, frames, at: int, axis: int = 1, variant: str = "fixed",
                 tail: int = 60) -> list[Violation]:
    """Feed ``frames`` [(role, cob, data)] to a fresh node right before its ``at``-th genuine
    frame, then ``tail`` more genuine items, then stop() it; every violation on the way."""
    limit = at + tail
    if kind == "controller":
        limit = (at + tail) // 7 + 20         # the peer counts cycles: 7 STATUS each
    ep = Episode(kind, "scripted", 0, 0, axis, variant, 0.0, False, limit)
    driver, _counts, _node = run_episode(ep, session, script=(frames, at))
    return driver.violations


# --- the campaign ----------------------------------------------------------------------------

@dataclasses.dataclass
class NodeStats:
    kind: str
    frames: int = 0
    by_source: dict = dataclasses.field(default_factory=lambda: {
        "genuine": 0, "random": 0, "mutated": 0, "adversarial": 0})
    by_generator: dict = dataclasses.field(default_factory=dict)
    episodes: int = 0
    variants: dict = dataclasses.field(default_factory=dict)
    pacings: dict = dataclasses.field(default_factory=dict)
    rejected_by_reason: dict = dataclasses.field(default_factory=dict)
    violations: int = 0
    wall_s: float = 0.0

    @property
    def rate(self) -> float:
        return self.frames / self.wall_s if self.wall_s else 0.0


@dataclasses.dataclass
class FuzzResult:
    stats: dict
    violations: list          # every violation (one per failed episode at most)
    distinct: dict            # signature -> first Violation
    interrupted: bool = False

    def summary(self, max_lines: int = 40) -> str:
        lines = [format_table(self)]
        return "\n".join(lines[:max_lines])

    def to_dict(self) -> dict:
        return {"nodes": {k: {**dataclasses.asdict(s), "frames_per_s": s.rate}
                          for k, s in self.stats.items()},
                "violations": len(self.violations),
                "distinct_violations": [v.to_dict() for v in self.distinct.values()]}


def write_replay(path: Path, ep: Episode, session: dict, driver: Driver, v: Violation) -> None:
    cut = driver.log[:v.log_length] if v.log_length else driver.log   # up to the violation
    doc = {"version": 1, "episode": dataclasses.asdict(ep), "violation": v.to_dict(),
           "config": session["config"], "drives": session["drives"],
           "n_cycles": session["n_cycles"], "pacing": session["pacing"], "events": cut}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))


def fuzz(sessions, kinds=KINDS, generators=GENERATORS, frames_per_generator: int = 10_000,
         seed: int = 0, out_dir: Path | None = None, progress: Callable[[str], None] | None = None,
         max_episode_frames: int | None = None) -> FuzzResult:
    """Episodes until each node kind got ``frames_per_generator`` frames per generator.
    ``sessions``: one recorded session or a list (e.g. lockstep and real time), used in turn."""
    if isinstance(sessions, dict):
        sessions = [sessions]
    stats = {k: NodeStats(k) for k in kinds}
    violations, distinct = [], {}
    last_progress = time.monotonic()
    interrupted = False
    for kind in kinds:
        if interrupted:
            break
        st = stats[kind]
        t_kind = time.monotonic()
        for gen in generators:
            if interrupted:
                break
            fed = 0
            index = 0
            while fed < frames_per_generator:
                session = sessions[index % len(sessions)]
                ep = plan_episode(kind, gen, seed, index, session, len(sessions))
                index += 1
                budget = frames_per_generator - fed
                if max_episode_frames:
                    budget = min(budget, max_episode_frames)
                try:
                    driver, counts, node = run_episode(ep, session, budget)
                except KeyboardInterrupt:
                    interrupted = True
                    break
                fed += driver.frames
                st.frames += driver.frames
                st.episodes += 1
                st.variants[ep.variant] = st.variants.get(ep.variant, 0) + 1
                st.pacings[session["pacing"]] = st.pacings.get(session["pacing"], 0) + 1
                st.by_generator[gen] = st.by_generator.get(gen, 0) + driver.frames
                for k, n in counts.items():
                    st.by_source[k] += n
                for reason, n in node.counters.rejected_by_reason.items():
                    st.rejected_by_reason[reason] = st.rejected_by_reason.get(reason, 0) + n
                if driver.violations:
                    st.violations += 1
                    v = driver.violations[0]
                    violations.append(v)
                    if v.signature not in distinct:
                        distinct[v.signature] = v
                        if out_dir is not None:
                            name = f"violation-{len(distinct):03d}-{kind}.json"
                            v.replay_file = str(out_dir / name)
                            write_replay(out_dir / name, ep, session, driver, v)
                            if len(distinct) == 1:
                                write_replay(out_dir / "first-violation.json", ep, session, driver, v)
                if driver.frames == 0:
                    break
                now = time.monotonic()
                if progress is not None and now - last_progress > 2.0:
                    last_progress = now
                    wall = now - t_kind
                    progress(f"{kind:10s} {gen:11s} {st.frames:9d} frames  "
                             f"{st.frames / max(wall, 1e-9):8.0f} frames/s  episodes {st.episodes:5d}  "
                             f"violations {st.violations} ({len(distinct)} distinct overall)")
        st.wall_s = time.monotonic() - t_kind
    return FuzzResult(stats, violations, distinct, interrupted)


def format_table(result: FuzzResult) -> str:
    rows = []
    hdr = (f"{'node':11s} {'frames':>9s} {'genuine':>9s} {'random':>8s} {'mutated':>8s} "
           f"{'advers.':>8s} {'episodes':>8s} {'violations':>10s} {'wall [s]':>9s} {'frames/s':>9s}")
    rows += [hdr, "-" * len(hdr)]
    for k, s in result.stats.items():
        b = s.by_source
        rows.append(f"{k:11s} {s.frames:9d} {b['genuine']:9d} {b['random']:8d} {b['mutated']:8d} "
                    f"{b['adversarial']:8d} {s.episodes:8d} {s.violations:10d} {s.wall_s:9.1f} "
                    f"{s.rate:9.0f}")
    for k, s in result.stats.items():
        if s.rejected_by_reason:
            rows.append(f"\n{k}: rejected by reason (node counters)")
            for reason, n in sorted(s.rejected_by_reason.items(), key=lambda kv: -kv[1]):
                rows.append(f"  {n:9d}  {reason}")
    if result.distinct:
        rows.append(f"\n{len(result.distinct)} distinct invariant violation(s) "
                    f"({len(result.violations)} episode(s) failed):")
        for v in result.distinct.values():
            rows.append(f"  - {v.line()}")
            rows.append(f"      seed {v.seed}, {v.generator} episode {v.episode}, frame {v.frame_index}"
                        + (f", replay: {rel(v.replay_file)}" if v.replay_file else ""))
    else:
        rows.append("\nno invariant violations")
    return "\n".join(rows)


# --- replay and minimization -----------------------------------------------------------------

def replay(doc: dict, target: tuple | None = None) -> list[Violation]:
    """Feed a violation file's events to a fresh node; stops once the violation of
    ``target`` (default: the file's own) or, with target (), any violation happened."""
    if target is None and doc.get("violation"):
        target = Violation(**doc["violation"]).signature
    ep = Episode(**doc["episode"])
    key = json.dumps(doc["config"], sort_keys=True)
    session = _REPLAY_SESSIONS.setdefault(key, {
        "config": doc["config"], "drives": doc["drives"], "n_cycles": doc["n_cycles"],
        "pacing": doc["pacing"]})
    node = instrument(make_node(ep.kind, session, ep.axis, ep.variant))
    checker = Checker(ep.kind, node, session, ep.axis)
    driver = Driver(ep.kind, node, checker)
    for ev in doc["events"]:
        if driver.fatal or (driver.violations and (not target or any(
                v.signature == tuple(target) for v in driver.violations))):
            break
        if ev[0] == "start":
            driver.start(ev[1])
        elif ev[0] == "f":
            _, role, cob, data, t, src = ev
            driver.frame(role, cob, bytes.fromhex(data), t, src)
        elif ev[0] == "a":
            driver.advance(ev[1])
        elif ev[0] == "s":
            driver.stop(ev[1])
        elif ev[0] == "x":        # a loss the generator made: timeouts that follow are legit
            checker.excuse_loss(ev[1], "loss")
    return driver.violations


_REPLAY_SESSIONS: dict = {}


def minimize(doc: dict, budget_s: float = 120.0, log=None) -> dict:
    """Greedy delta debugging: drop chunks of events while the same violation (node
    kind, invariant, code location, message shape) still happens.  First only the
    fuzzed frames go; then, except for the controller (for which a missing genuine
    frame is a loss that legitimately faults it), genuine ones too."""
    target = tuple(Violation(**doc["violation"]).signature)
    events = list(doc["events"])
    head = [e for e in events[:1] if e[0] == "start"]
    body = events[len(head):]
    t_end = time.monotonic() + budget_s

    def reproduces(evs) -> bool:
        vs = replay({**doc, "events": head + evs}, target)
        return any(v.signature == target for v in vs)

    def shrink(body, removable) -> list:
        chunk = max(1, len(body) // 2)
        while chunk >= 1 and time.monotonic() < t_end:
            i, removed = 0, False
            while i < len(body) and time.monotonic() < t_end:
                part = body[i:i + chunk]
                if not any(removable(e) for e in part):
                    i += chunk
                    continue
                trial = body[:i] + [e for e in part if not removable(e)] + body[i + chunk:]
                if trial and reproduces(trial):
                    body, removed = trial, True
                else:
                    i += chunk
            if log:
                log(f"minimize: chunk {chunk}: {len(body)} events")
            if not removed:
                chunk //= 2
        return body

    body = shrink(body, lambda e: not (e[0] == "f" and e[-1] == "genuine"))
    if Episode(**doc["episode"]).kind != "controller":
        body = shrink(body, lambda e: True)
    return {**doc, "events": head + body}


def describe_events(events) -> str:
    lines = []
    for ev in events:
        if ev[0] == "f":
            _, role, cob, data, t, src = ev
            data_b = bytes.fromhex(data)
            try:
                kind, value = p.decode(cob, data_b)
                what = f"{kind.name} {value}"
            except p.ProtocolError as e:
                what = f"(does not decode: {e})"
            except Exception as e:      # noqa: BLE001
                what = f"({type(e).__name__})"
            lines.append(f"  t={t / 1e6:10.3f} ms {src:11s} {role:5s} 0x{cob & 0xFFFFFFFFFFFFFFFF:03x} "
                         f"[{len(data_b):2d}] {data} {what[:160]}")
        elif ev[0] == "a":
            lines.append(f"  t={ev[1] / 1e6:10.3f} ms advance time")
        elif ev[0] == "s":
            lines.append(f"  t={ev[1] / 1e6:10.3f} ms stop()")
        elif ev[0] == "x":
            lines.append(f"  t={ev[1] / 1e6:10.3f} ms (a genuine frame lost or delayed: "
                         f"timeouts from here are legitimate)")
        else:
            lines.append(f"  t={ev[1] / 1e6:10.3f} ms start()")
    return "\n".join(lines)


# --- the decoders ------------------------------------------------------------------------------

def check_decoder(cob, data: bytes) -> str | None:
    """``protocol.decode`` either raises a ProtocolError or returns a frame whose length is
    its kind's and whose numbers are finite; anything else is a finding."""
    try:
        kind, value = p.decode(cob, data)
    except p.ProtocolError:
        return None
    except Exception as e:      # noqa: BLE001
        return f"decode(0x{cob:x}, {data.hex()}) raised {type(e).__name__}: {e}"
    if len(data) != kind.length:
        return f"decode(0x{cob:x}, {data.hex()}) accepted {len(data)} bytes for {kind.name}"
    bad = _finite_fields(value, kind.name)
    if bad:
        return f"decode(0x{cob:x}, {data.hex()}) gave non-finite {bad}"
    return None


# --- a hostile sender for closed-loop runs -------------------------------------------------

UNUSED_COB_ID = 0x7FF     # no node sends it: subscribing to it is subscribing to nothing


class HostileSender:
    """Factory for a tenth bus node (a ``robot_bus.node.Node``) that injects random and
    mutated frames onto both buses on its timer, at ``rate_hz`` of wall time.

    ``cycle_of()`` (optional) peeks at the master's cycle so that forged frames carry
    plausible cycle counters.  NMT commands and SDO requests that decode are never
    sent: a second master that reconfigures the robot is not what this checks.
    """

    def __new__(cls, session: dict, rate_hz: float = 300.0, seed: int = 0,
                cycle_of: Callable[[], int] | None = None, until: Callable[[], bool] | None = None,
                roles: tuple[str, ...] = ("robot", "plant")):
        from robot_bus.node import Node

        class _Hostile(Node):
            name = "hostile-sender"
            node_id = 0x7E

            def __init__(self):
                super().__init__(heartbeat_period_s=0)
                self.rng = random.Random(seed)
                self.period_ns = int(1e9 / rate_hz)
                self._next = None
                self.sent = 0
                self.log: deque = deque(maxlen=500)     # (t, master's cycle, role, cob, hex)
                self.ctx = Context("controller", 1, session, None)
                # valid frames of the session to mutate; no NMT, no SDO request (see above)
                self.templates = [
                    Frame(r, c, d, t) for n in ("plant", "joint-1", "joint-4", "robot-controller")
                    for r, c, d, t in session_inputs(session, n)
                    if c != p.NMT_ID and not p.SDO_REQUEST_BASE <= c < p.SDO_REQUEST_BASE + 0x80]
                self.ctx.kind = "joint"
                self.mut = MutatedGenerator(self.rng, self.ctx, 1.0, True, 10 ** 9)

            def subscriptions(self):
                return {"robot": [UNUSED_COB_ID], "plant": [UNUSED_COB_ID]}

            def start(self, now_ns):
                self._next = now_ns + self.period_ns

            def next_deadline_ns(self):
                return self._next

            def on_frame(self, role, arbitration_id, data, now_ns):
                pass

            def on_timer(self, now_ns):
                if until is not None and until():
                    self.done = True
                    return
                n = 1 + (now_ns - self._next) // self.period_ns
                for _ in range(min(int(n), 20)):
                    f = self.forge(now_ns)
                    if f is not None and f.role in roles:
                        self.send(f.role, f.cob, f.data, fd=len(f.data) > 8)
                        self.sent += 1
                        self.log.append((now_ns, self.ctx.cycle, f.role, f.cob, f.data.hex()))
                self._next = now_ns + self.period_ns

            def forge(self, now_ns) -> Frame | None:
                rng, ctx = self.rng, self.ctx
                ctx.cycle = cycle_of() if cycle_of is not None else ctx.cycle
                if rng.random() < 0.5:
                    ctx.axis = rng.randint(1, 7)
                    f = random_frame(rng, ctx, now_ns)
                    f.cob &= 0x7FF
                else:
                    t = rng.choice(self.templates)
                    t = t.with_(data=set_cycle(t.data, t.cob, ctx.cycle + rng.choice((0, 1, 1, 2))))
                    ctx.axis = (t.cob & 0x7F) if 1 <= (t.cob & 0x7F) <= 7 else 1
                    ctx.last[t.cob] = t.data
                    items = [i for i in self.mut.around(t, now_ns) if isinstance(i, Frame)
                             and i.src == "mutated"]
                    if not items:
                        return None
                    f = items[0]
                    if not 0 <= f.cob <= 0x7FF:
                        return None
                if f.cob == p.NMT_ID:
                    try:
                        p.decode_nmt(f.data)
                        return None
                    except p.ProtocolError:
                        pass
                if p.SDO_REQUEST_BASE <= f.cob <= p.SDO_REQUEST_BASE + 0x7F:
                    try:
                        p.decode_sdo(f.data)
                        return None
                    except p.ProtocolError:
                        pass
                if len(f.data) > 64:
                    f.data = f.data[:64]
                if len(f.data) > 8 and len(f.data) not in CAN_FD_LENGTHS:
                    f.data = f.data.ljust(min(x for x in CAN_FD_LENGTHS if x >= len(f.data)), b"\0")
                return f

        return _Hostile()


def closed_loop_run(cfg, session: dict | None = None, rate_hz: float = 0.0, seed: int = 0,
                    timeout_s: float = 300.0, roles: tuple[str, ...] = ("robot", "plant")):
    """The nine nodes in one process over python-can ``virtual`` (robot_bus.node.run_in_process),
    plus a hostile sender on the buses ``roles`` when ``rate_hz`` > 0.  Returns (nodes,
    hostile or None)."""
    from robot_bus.node import run_in_process as run_nodes
    from robot_emu.wiring import NODE_NAMES, Built, build_node, open_node_buses
    built = Built(cfg)
    nodes = {n: build_node(n, built, record=True) for n in NODE_NAMES}
    ctrl = nodes["robot-controller"]
    all_nodes = list(nodes.values())
    hostile = None
    if rate_hz > 0:
        hostile = HostileSender(session, rate_hz, seed, cycle_of=lambda: max(ctrl.cycle, 0),
                                until=lambda: ctrl.done, roles=roles)
        all_nodes.append(hostile)
    buses = {n.name: open_node_buses(n, cfg.bus) for n in all_nodes}
    try:
        run_nodes(all_nodes, buses, timeout_s=timeout_s)
    finally:
        for b in buses.values():
            for bb in set(b.values()):
                bb.shutdown()
    return nodes, hostile


# --- the sanitizer build -------------------------------------------------------------------

SANITIZE = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer",
            "-g", "-O1"]
ASAN_EXIT, UBSAN_EXIT = 86, 87


def build_sanitized_kernel(dest: Path) -> Path:
    """Compile the kernel (every source with the package build's flags: both variants,
    the fixed one and the joint's wire cycle also -mgeneral-regs-only) with ASan/UBSan into ``dest/c_kernels``, a copy of the package
    to put first on PYTHONPATH.  Raises RuntimeError with the compiler's words."""
    import importlib.util
    from cffi import FFI
    src = ROOT / "c_kernels"
    spec = importlib.util.spec_from_file_location("_fuzz_build_joint_law", src / "build_joint_law.py")
    bjl = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bjl)
    pkg = dest / "c_kernels"
    pkg.mkdir(parents=True, exist_ok=True)
    for f in src.iterdir():
        if f.suffix in (".c", ".h") or f.name == "__init__.py":
            shutil.copy(f, pkg / f.name)
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise RuntimeError("no C compiler on PATH")
    objects = []
    for _library, info in bjl.C_LIBRARIES:      # the package build's sources and flags
        for source in info["sources"]:
            name = Path(source).name
            obj = dest / (name[:-2] + ".o")
            r = subprocess.run([cc, *info["cflags"], "-fPIC", *SANITIZE, "-I", str(pkg), "-c",
                                str(pkg / name), "-o", str(obj)], capture_output=True, text=True)
            if r.returncode != 0:
                raise RuntimeError(f"{name}: {r.stderr.strip()[-600:]}")
            objects.append(str(obj))
    ffi = FFI()
    ffi.cdef(bjl.cdef(pkg))
    ffi.set_source("c_kernels._joint_law", bjl.PREAMBLE,
                   sources=[str(pkg / "joint_law_bench.c")], include_dirs=[str(pkg)],
                   extra_objects=objects, extra_compile_args=SANITIZE,
                   extra_link_args=["-fsanitize=address,undefined"])
    try:
        so = Path(ffi.compile(tmpdir=str(dest), verbose=False))
    except Exception as e:      # noqa: BLE001 - distutils errors carry the compiler output
        raise RuntimeError(f"cffi build: {e}") from e
    nm = shutil.which("nm")
    if nm:
        syms = subprocess.run([nm, "-D", str(so)], capture_output=True, text=True).stdout
        if "__asan_" not in syms or "__ubsan_" not in syms:
            raise RuntimeError(f"{so} is not instrumented (no __asan_/__ubsan_ symbols)")
    return so


def sanitizer_env(dest: Path) -> dict:
    cc = shutil.which("gcc") or shutil.which("cc") or "gcc"
    libasan = subprocess.run([cc, "-print-file-name=libasan.so"], capture_output=True,
                             text=True).stdout.strip()
    if not libasan or not os.path.isabs(libasan) or not os.path.exists(libasan):
        raise RuntimeError(f"the compiler has no libasan.so ({libasan!r})")
    env = dict(os.environ)
    env["LD_PRELOAD"] = libasan
    env["ASAN_OPTIONS"] = f"detect_leaks=0:exitcode={ASAN_EXIT}:abort_on_error=0"
    env["UBSAN_OPTIONS"] = f"halt_on_error=1:print_stacktrace=1:exitcode={UBSAN_EXIT}"
    env["PYTHONPATH"] = os.pathsep.join([str(dest), str(ROOT)] + (
        [env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env["FUZZ_NODES_SANITIZED_KERNEL"] = str(dest / "c_kernels")
    return env


def run_asan(args, session_path: Path, log) -> int:
    with tempfile.TemporaryDirectory(prefix="fuzz-asan-") as tmp:
        dest = Path(tmp)
        t0 = time.monotonic()
        try:
            so = build_sanitized_kernel(dest)
            env = sanitizer_env(dest)
        except RuntimeError as e:
            log(f"error: cannot build the sanitizer kernel: {e}")
            return 2
        log(f"asan: built {so.name} with {' '.join(SANITIZE[:2])} in {time.monotonic() - t0:.1f} s")
        cmd = [sys.executable, str(Path(__file__).resolve()), "--session", str(session_path),
               "--frames-per-node", str(args.frames_per_node), "--nodes", args.nodes,
               "--generators", args.generators, "--seed", str(args.seed), "--out", str(args.out),
               "--asan-child"]
        if args.json:
            cmd.append("--json")
        r = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        sys.stdout.write(r.stdout)
        sys.stderr.write(r.stderr)
        if r.returncode in (ASAN_EXIT, UBSAN_EXIT) or "runtime error:" in r.stderr or \
                "AddressSanitizer" in r.stderr:
            log(f"asan: the sanitizers stopped the fuzz (exit {r.returncode}); see above")
            return 1
        return r.returncode


# --- the command line --------------------------------------------------------------------------

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames-per-node", type=int, default=100_000,
                    help="frames fed to each node kind, split over the generators")
    ap.add_argument("--nodes", default=",".join(KINDS), help="joint,plant,controller")
    ap.add_argument("--generators", default=",".join(GENERATORS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--asan", action="store_true",
                    help="rebuild the C kernel with ASan/UBSan and fuzz it in a subprocess")
    ap.add_argument("--json", action="store_true", help="the result as JSON on stdout")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "fuzz",
                    help="where violation replay files go")
    ap.add_argument("--session", type=Path, help="a recorded session (JSON) instead of recording one")
    ap.add_argument("--session-s", type=float, default=0.5, help="emulated length of the recording")
    ap.add_argument("--pacing", default="lockstep,realtime",
                    help="the pacings to record sessions for and fuzz in turn")
    ap.add_argument("--replay", type=Path, help="replay a violation file and check it again")
    ap.add_argument("--minimize", action="store_true", help="with --replay: shrink the sequence")
    ap.add_argument("--show", action="store_true", help="with --replay: print the events")
    ap.add_argument("--asan-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731

    if args.asan_child:
        import c_kernels._joint_law as jl
        want = os.environ.get("FUZZ_NODES_SANITIZED_KERNEL")
        if not want or not str(Path(jl.__file__).resolve()).startswith(str(Path(want).resolve())):
            log(f"error: loaded {jl.__file__}, not the sanitizer build in {want}")
            return 2
        log(f"asan: fuzzing against {jl.__file__}")

    if args.replay:
        doc = json.loads(args.replay.read_text())
        if args.minimize:
            doc = minimize(doc, log=log)
            out = args.replay.with_suffix(".min.json")
            out.write_text(json.dumps(doc))
            log(f"minimized to {len(doc['events'])} events: {out}")
        violations = replay(doc)
        if args.show or args.minimize:
            print(describe_events(doc["events"]))
        for v in violations:
            print(v.line())
        if not violations:
            print("no violation: the sequence passes now")
        return 1 if violations else 0

    kinds = [k.strip() for k in args.nodes.split(",") if k.strip()]
    gens = [g.strip() for g in args.generators.split(",") if g.strip()]
    for k in kinds:
        if k not in KINDS:
            ap.error(f"--nodes: {k!r} is not one of {', '.join(KINDS)}")
    for g in gens:
        if g not in GENERATORS:
            ap.error(f"--generators: {g!r} is not one of {', '.join(GENERATORS)}")
    if args.session:
        sessions = load_session(args.session)
        session_path = args.session
    else:
        t0 = time.monotonic()
        sessions = [record_session(session_config(args.session_s, pacing))
                    for pacing in args.pacing.split(",")]
        session_path = args.out / "session.json"
        save_session(sessions, session_path)
        log(f"recorded {len(sessions)} session(s) of {args.session_s} s ({args.pacing}) in "
            f"{time.monotonic() - t0:.1f} s: {rel(str(session_path))}")
    if args.asan:
        return run_asan(args, session_path, log)
    per_gen = max(1, args.frames_per_node // len(gens))
    result = fuzz(sessions, kinds, gens, per_gen, args.seed, args.out, progress=log)
    if result.interrupted:
        log("interrupted: the table covers what ran so far")
    if args.asan_child and "joint" in result.stats:
        used = result.stats["joint"].variants
        if not all(used.get(v) for v in VARIANTS):
            log(f"error: the joint fuzz did not run both kernel variants: {used}")
            return 2
    if args.json:
        print(json.dumps(result.to_dict(), indent=1))
    else:
        print(format_table(result))
    return 1 if result.violations else 0


if __name__ == "__main__":
    sys.exit(main())
