"""What the operating system grants a time-critical process, asked for once.

A node of the emulated robot (and the capture replayer) asks for these at
start-up; each is optional, and a refusal is one note, never an error, so the
same command runs as root on a tuned box, in a container, or as a user:

- timer slack 1 ns (``prctl``, called here only, as for ``die_with_parent``):
  the default 50 us lets every sleep overshoot;
- pinning to one CPU (``sched_setaffinity``), on request;
- SCHED_FIFO at a priority (``sched_setscheduler``), on request;
- all memory locked (``mlockall``), on request: no page fault inside a cycle;
- the garbage collector frozen (``freeze_gc``): what start-up built is never
  scanned again and no automatic collection runs inside a cycle.

Priorities of the robot's nodes (``NODE_PRIORITIES``): the controller, whose SYNC
starts every cycle, above the plant above the joints.  SENSORS head every
cycle's critical path: with the plant below the joints, its SENSORS waited for
all seven joints to take their COMMAND and then went out one by one, each
preempted by the joint it woke (first SENSORS ~260 us after SYNC, the last
STATUS ~800 us, on a 2-core host); above them it sends all seven at once (the
first ~100 us after SYNC), and its integration, which needs every joint's
MOTOR_TORQUE, never holds up a joint that still has to answer.
"""
from __future__ import annotations

import ctypes
import gc
import os
from typing import Callable

PR_SET_PDEATHSIG = 1                           # linux/prctl.h
PR_SET_TIMERSLACK, PR_GET_TIMERSLACK = 29, 30
MCL_CURRENT, MCL_FUTURE = 1, 2

# the controller spins this long before each SYNC deadline instead of sleeping: on a
# 2-core host 200 us kept the SYNC period's p99 within 30 us of 1 ms but missed more
# cycles (the spin is CPU the joints' answers need), and 0 missed more too
SYNC_SPIN_S = 50e-6
# SCHED_FIFO priority of each kind of node (1..99); below the kernel's own threads (99, 50)
NODE_PRIORITIES = {"robot-controller": 45, "joint": 40, "plant": 42}


def node_priority(node_name: str) -> int:
    """The SCHED_FIFO priority of a node of the robot, by its name."""
    kind = "joint" if node_name.startswith("joint-") else node_name
    return NODE_PRIORITIES.get(kind, min(NODE_PRIORITIES.values()))


def _libc():
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def prctl(option: int, arg: int = 0) -> int:
    """``prctl(option, arg)`` of this process, the one place it is called: its result,
    or -1 where the C library has none (not Linux)."""
    libc = _libc()
    call = getattr(libc, "prctl", None)
    if call is None:
        return -1
    return call(option, arg, 0, 0, 0)


def die_with_parent(signum: int) -> bool:
    """Ask for ``signum`` when the parent process dies (PR_SET_PDEATHSIG), so a child
    never outlives whoever started it; safe between fork and exec.  Whether granted."""
    try:
        return prctl(PR_SET_PDEATHSIG, signum) == 0
    except OSError:
        return False


def timer_slack_ns() -> int:
    """This thread's timer slack, ns (-1: unknown)."""
    return prctl(PR_GET_TIMERSLACK)


def set_timer_slack_ns(slack_ns: int) -> bool:
    return prctl(PR_SET_TIMERSLACK, slack_ns) == 0


def realtime_setup(*, priority: int | None = None, cpu: int | None = None,
                   lock_memory: bool = False) -> tuple[list[str], Callable[[], None]]:
    """Tighten this thread's timing where the OS allows: (notes, undo).

    Always: timer slack 1 ns.  On request: SCHED_FIFO at ``priority``, pinning
    to ``cpu``, ``mlockall``.  Refusals (no permission, no such CPU, a memlock
    limit) are noted, never raised.
    """
    notes: list[str] = []
    undo: list[Callable[[], None]] = []
    libc = _libc()
    old = timer_slack_ns()
    if old >= 0 and set_timer_slack_ns(1):
        notes.append(f"timer slack 1 ns (was {old} ns)")
        undo.append(lambda: set_timer_slack_ns(old))
    else:
        notes.append("timer slack unchanged (no prctl here, or it refused)")
    if cpu is not None:
        try:
            old_cpus = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {cpu})
            notes.append(f"pinned to CPU {cpu}")
            undo.append(lambda: os.sched_setaffinity(0, old_cpus))
        except (OSError, ValueError, AttributeError) as exc:
            notes.append(f"not pinned to CPU {cpu}: {exc}")
    if priority is not None:
        try:
            old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            notes.append(f"SCHED_FIFO priority {priority}")
            undo.append(lambda: os.sched_setscheduler(0, old_policy, old_param))
        except (OSError, ValueError, AttributeError) as exc:
            notes.append(f"no SCHED_FIFO priority {priority} ({exc}); "
                         f"runs at normal priority")
    if lock_memory:
        mlockall = getattr(libc, "mlockall", None)
        if mlockall is not None and mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            notes.append("memory locked")
            undo.append(lambda: libc.munlockall())
        else:
            err = ctypes.get_errno() if mlockall is not None else 0
            notes.append(f"memory not locked (mlockall: {os.strerror(err) if err else 'missing'};"
                         f" `ulimit -l` too low?)")

    def undo_all() -> None:
        for u in reversed(undo):
            try:
                u()
            except OSError:
                pass
    return notes, undo_all


def freeze_gc() -> str:
    """Collect once, freeze what survives, disable automatic collection; the note."""
    gc.collect()
    gc.freeze()
    gc.disable()
    return "gc frozen after start-up"
