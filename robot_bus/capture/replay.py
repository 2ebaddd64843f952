"""Replaying a capture onto live buses (``robot-emu replay``; docs/capture.md, "Replay").

Two halves:

- A pure core, no I/O: which frames (``Selection`` -> ``select_frames``: time
  window, channels, IDs, sending nodes; error frames are skipped and counted),
  when (``schedule_ns``: speed and gap skipping), where (``parse_remap`` and
  ``resolve_targets``: capture channel -> bus endpoint).  Tests assert on
  these, not on wall-clock time.
- ``play``: sends a ``Plan`` through python-can buses and measures the timing
  error of every frame.

Timing: frame i of repetition k is due at ``t0 + k * period + offset_i``
(``time.perf_counter_ns``, CLOCK_MONOTONIC).  The sender sleeps until
``spin_ns`` before the due instant, then spins on ``perf_counter_ns``; every
message, bound ``send`` and due offset is computed before the first frame and
nothing is allocated per frame but the clock's ints.  The timing error of a
frame is the instant taken right *before* ``bus.send`` minus its due instant
(the send instant the scheduler controls); the time ``bus.send`` itself takes
is measured too and reported beside it.  Error samples are kept for the last
``MAX_TIMING_SAMPLES`` frames (a ring, for endless loops); the maximum and
the count cover every frame.
"""
from __future__ import annotations

import array
import gc
import math
import os
import signal
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping, Sequence

import can

from ..frames import CONTROLLER_NAME, NODE_NAME_BY_ID, PLANT_NAME, node_name
from ..protocol import (CONTROLLER_NODE_ID, JOINT_NODE_IDS, PLANT_NODE_ID, UnknownFrameError,
                        classify)
from ..transport import BusConfig, BusEndpoint, open_bus
from .frames import CaptureError, CapturedFrame

DEFAULT_SPIN_US = 300          # sleep until this long before a frame is due, then spin
DEFAULT_RT_PRIORITY = 10       # SCHED_FIFO, tried by robot-emu replay; low among RT tasks
START_DELAY_NS = 2_000_000     # the first frame is due this long after play() starts
MAX_TIMING_SAMPLES = 2_000_000  # per-frame samples kept (2 x 8 bytes each)
STOP_POLL_S = 0.1              # a long sleep wakes this often to see Ctrl-C / progress
PROGRESS_SLACK_NS = 200_000    # progress is printed only in a wait at least this long ...
PROGRESS_FORCE_NS = 1_000_000_000  # ... or when it is this overdue (no such wait came)
BUSY_WINDOW_NS = 100_000_000   # the spin budget is counted per window of this length
RT_BUSY_FRACTION = 0.6         # under SCHED_FIFO/RR: spin only while awake less than this share of a window

#: skip reasons, in the order a frame is tested
SKIP_TIME, SKIP_CHANNEL, SKIP_ERROR, SKIP_ID, SKIP_NODE = (
    "outside start_s/end_s", "channel not selected", "error frame (not sendable)",
    "ID not selected", "node not selected")

#: names --nodes accepts: the launcher's node names, and a few aliases
# the nodes' names (robot_bus.frames) and the controller's short aliases
NODE_IDS_BY_NAME = {**{name: node_id for node_id, name in NODE_NAME_BY_ID.items()},
                    "controller": CONTROLLER_NODE_ID, "rc": CONTROLLER_NODE_ID}


# --- which frames ----------------------------------------------------------------------

def parse_ids(text: str) -> tuple[tuple[int, int], ...]:
    """``0x080,0x200,0x181-0x187`` -> inclusive ranges; decimal works too (int(x, 0))."""
    ranges = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        lo_text, sep, hi_text = item.partition("-")
        try:
            lo = int(lo_text.strip(), 0)
            hi = int(hi_text.strip(), 0) if sep else lo
        except ValueError:
            raise CaptureError(f"CAN ID list {text!r}: {item!r} is not an identifier or a "
                               f"range; write e.g. 0x080,0x200,0x181-0x187") from None
        if not 0 <= lo <= hi <= 0x1FFFFFFF:
            raise CaptureError(f"CAN ID list {text!r}: {item!r} is not a range of CAN "
                               f"identifiers (0 <= low <= high <= 0x1FFFFFFF)")
        ranges.append((lo, hi))
    if not ranges:
        raise CaptureError(f"CAN ID list {text!r}: no identifier given; write e.g. "
                           f"0x080,0x181-0x187")
    return tuple(ranges)


def parse_nodes(text: str) -> frozenset[int]:
    """``joint-3,robot-controller,plant`` (also ``joints``, ``3``) -> node ids."""
    ids: set[int] = set()
    for item in (t.strip().lower() for t in text.split(",")):
        if not item:
            continue
        if item == "joints":
            ids.update(JOINT_NODE_IDS)
        elif item.isdigit() and int(item) in JOINT_NODE_IDS:
            ids.add(int(item))
        elif item in NODE_IDS_BY_NAME:
            ids.add(NODE_IDS_BY_NAME[item])
        else:
            raise CaptureError(f"node list {text!r}: {item!r} is not a node; nodes: "
                               f"{CONTROLLER_NAME}, {PLANT_NAME}, "
                               f"{node_name(JOINT_NODE_IDS[0])} .. "
                               f"{node_name(JOINT_NODE_IDS[-1])} (or joints)")
    if not ids:
        raise CaptureError(f"node list {text!r}: no node given")
    return frozenset(ids)


def sender_node(arbitration_id: int, is_extended: bool = False) -> int | None:
    """The node that sends this frame in the protocol (docs/protocol.md), None if none.

    SYNC, COMMAND, NMT and SDO requests are the controller's; SENSORS the
    plant's; STATUS, MOTOR_TORQUE, EMCY, heartbeats and SDO responses belong to
    the node in their COB-ID.
    """
    if is_extended:
        return None
    try:
        kind = classify(arbitration_id)
    except UnknownFrameError:
        return None
    if kind.name in ("SYNC", "COMMAND", "NMT", "SDO_REQUEST"):
        return CONTROLLER_NODE_ID
    if kind.name == "SENSORS":
        return PLANT_NODE_ID
    return kind.node_id


@dataclass(frozen=True)
class Selection:
    """What to replay; None everywhere means every sendable frame."""

    start_s: float | None = None      # relative to the capture's first frame, inclusive
    end_s: float | None = None        # exclusive
    channels: frozenset[str] | None = None
    ids: tuple[tuple[int, int], ...] | None = None
    nodes: frozenset[int] | None = None

    def check(self) -> None:
        for name, v in (("start_s", self.start_s), ("end_s", self.end_s)):
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise CaptureError(f"{name} {v}: must be a time >= 0 s from the capture's "
                                   f"first frame")
        if self.start_s is not None and self.end_s is not None and not self.start_s < self.end_s:
            raise CaptureError(f"start_s {self.start_s} is not before end_s {self.end_s}")


@dataclass
class Selected:
    frames: list[CapturedFrame]
    first_ns: int | None                         # the capture's first frame
    last_ns: int | None                          # the capture's last frame
    total: int                                   # frames looked at
    skipped: Counter = field(default_factory=Counter)   # reason -> frames

    def describe_skipped(self) -> str:
        return ", ".join(f"{n} {r}" for r, n in self.skipped.items() if n) or "none"


def select_frames(frames: Iterable[CapturedFrame], selection: Selection,
                  first_ns: int | None = None) -> Selected:
    """The frames to send, in order, and how many were skipped for which reason.

    ``first_ns``: the capture's first frame (the time origin of start_s/end_s);
    default: the first frame of ``frames``.
    """
    selection.check()
    start_ns = end_ns = None
    keep_ch, ids, nodes = selection.channels, selection.ids, selection.nodes
    out: list[CapturedFrame] = []
    skipped: Counter = Counter()
    total = 0
    last_ns = None
    node_cache: dict[tuple[int, bool], int | None] = {}
    for f in frames:
        total += 1
        if first_ns is None:
            first_ns = f.time_ns
        if start_ns is None:
            start_ns = first_ns + round(selection.start_s * 1e9) if selection.start_s is not None else None
            end_ns = first_ns + round(selection.end_s * 1e9) if selection.end_s is not None else None
        last_ns = f.time_ns if last_ns is None else max(last_ns, f.time_ns)
        if (start_ns is not None and f.time_ns < start_ns) or (end_ns is not None and f.time_ns >= end_ns):
            skipped[SKIP_TIME] += 1
        elif keep_ch is not None and f.channel not in keep_ch:
            skipped[SKIP_CHANNEL] += 1
        elif f.is_error:
            skipped[SKIP_ERROR] += 1
        elif ids is not None and not any(lo <= f.arbitration_id <= hi for lo, hi in ids):
            skipped[SKIP_ID] += 1
        elif nodes is not None:
            key = (f.arbitration_id, f.is_extended)
            if key not in node_cache:
                node_cache[key] = sender_node(*key)
            if node_cache[key] in nodes:
                out.append(f)
            else:
                skipped[SKIP_NODE] += 1
        else:
            out.append(f)
    # Capture.frames() comes in receive-time order; other iterables may not (stable sort)
    if any(out[i].time_ns > out[i + 1].time_ns for i in range(len(out) - 1)):
        out.sort(key=lambda f: f.time_ns)
    return Selected(out, first_ns, last_ns, total, skipped)


def select_from_capture(capture, selection: Selection) -> Selected:
    """``select_frames`` over a ``reader.Capture``, checking the channel names first."""
    names = capture.channel_names()
    if selection.channels is not None:
        unknown = sorted(set(selection.channels) - set(names))
        if unknown:
            raise CaptureError(f"channels: {', '.join(unknown)} not in {capture.path} "
                               f"(its channels: {', '.join(names) or 'none'})")
    return select_frames(capture.frames(), selection)


def explain_empty(selected: Selected, selection: Selection) -> str:
    """Why nothing is left to send, for the error message."""
    if selected.total == 0:
        return "the capture holds no raw CAN frames"
    span_s = (selected.last_ns - selected.first_ns) / 1e9
    if selection.start_s is not None and selection.start_s > span_s:
        return (f"start_s {selection.start_s} is after the capture's last frame "
                f"({span_s:.3f} s after its first)")
    return (f"no frame is left after the filters ({selected.total} in the capture; skipped: "
            f"{selected.describe_skipped()})")


# --- when -------------------------------------------------------------------------------

def schedule_ns(times_ns: Sequence[int], speed: float = 1.0,
                skip_gaps_s: float | None = None) -> list[int]:
    """Due offsets (ns after the first frame) for frames received at ``times_ns``.

    A gap longer than ``skip_gaps_s`` in the capture (capture time, before the
    speed applies) is shortened to ``skip_gaps_s``; then every offset is
    divided by ``speed``.  A frame earlier than its predecessor is due with it.
    """
    if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
        raise CaptureError(f"speed {speed}: must be a number > 0 (1 = original timing, "
                           f"2 = twice as fast)")
    cap_ns = None
    if skip_gaps_s is not None:
        if not (math.isfinite(skip_gaps_s) and skip_gaps_s >= 0):
            raise CaptureError(f"skip_gaps_s {skip_gaps_s}: must be a time >= 0 s")
        cap_ns = round(skip_gaps_s * 1e9)
    out = []
    acc = 0
    prev = times_ns[0] if len(times_ns) else 0
    for t in times_ns:
        gap = t - prev
        if gap < 0:
            gap = 0
        elif cap_ns is not None and gap > cap_ns:
            gap = cap_ns
        acc += gap
        prev = max(prev, t)
        out.append(acc if speed == 1 else round(acc / speed))
    return out


# --- where ------------------------------------------------------------------------------

def parse_remap(items: Iterable[str] | None) -> dict[str, str]:
    """canplayer's ``<write-if>=<log-if>`` assignments: ``DST=SRC`` sends the capture's
    channel SRC to the bus channel DST (``can0=vcan0``: vcan0's frames onto can0).
    Returned as {SRC: DST}."""
    out: dict[str, str] = {}
    for item in items or ():
        dst, sep, src = item.partition("=")
        src, dst = src.strip(), dst.strip()
        if not sep or not src or not dst or "=" in src:
            raise CaptureError(f"remap {item!r}: write BUS_CHANNEL=CAPTURE_CHANNEL, as "
                               f"canplayer does (<write-if>=<log-if>; e.g. can0=vcan0 sends the "
                               f"capture's vcan0 frames to can0, vcan0=robot_bus)")
        if src in out:
            raise CaptureError(f"remap: capture channel {src!r} is remapped twice "
                               f"({out[src]}={src}, {item})")
        out[src] = dst
    return out


def capture_channel_roles(metadata: Mapping[str, Mapping[str, str]]) -> dict[str, str]:
    """{capture channel: role} from the capture's ``robot_emu.capture`` metadata."""
    import json
    from . import META_CAPTURE
    text = (metadata.get(META_CAPTURE) or {}).get("channels")
    if not text:
        return {}
    try:
        channels = json.loads(text)
    except ValueError:
        return {}
    out = {}
    for name, info in channels.items():
        role = str(info.get("role", "")) if isinstance(info, dict) else ""
        # "robot+plant": one bus carried both; the robot endpoint is that bus
        out[name] = "robot" if role.startswith("robot") else ("plant" if role == "plant" else "")
    return out


@dataclass(frozen=True)
class Target:
    """Where one capture channel goes."""

    channel: str            # the capture channel
    name: str               # after --remap
    endpoint: BusEndpoint
    why: str                # how the name was resolved (printed in the banner)


def resolve_targets(channels: Iterable[str], remap: Mapping[str, str],
                    roles: Mapping[str, str], bus: BusConfig) -> dict[str, Target]:
    """capture channel -> Target.

    The name (after --remap) resolves as: ``robot_bus``/``plant_bus``, or a
    channel the capture's metadata gives a role -> that role's endpoint of
    ``bus`` (the current bus flags); anything else is a SocketCAN device.
    """
    channels = list(channels)
    unknown = sorted(set(remap) - set(channels))
    if unknown:
        raise CaptureError(f"remap: {', '.join(unknown)} is not a channel of the frames to "
                           f"replay (they are on {', '.join(sorted(channels)) or 'none'})")
    out = {}
    for ch in channels:
        name = remap.get(ch, ch)
        if name in ("robot_bus", "plant_bus"):
            role = name[:-4]
            ep, why = bus.endpoint(role), f"the {role} bus"
        elif roles.get(name):
            role = roles[name]
            ep, why = bus.endpoint(role), f"the {role} bus (the capture's {name})"
        else:
            ep, why = BusEndpoint("socketcan", name), "SocketCAN device"
        out[ch] = Target(ch, name, ep, why)
    return out


# --- the plan and the sender -------------------------------------------------------------

@dataclass
class Plan:
    frames: list[CapturedFrame]
    offsets_ns: list[int]
    targets: dict[str, Target]
    loops: int = 1                  # 0: until stopped
    loop_gap_ns: int = 0            # after a repetition's last frame, before the next's first

    def __post_init__(self):
        if len(self.frames) != len(self.offsets_ns):
            raise CaptureError(f"plan: {len(self.frames)} frames but {len(self.offsets_ns)} offsets")
        if not self.frames:
            raise CaptureError("nothing to replay: no frame selected")
        if not (isinstance(self.loops, int) and self.loops >= 0):
            raise CaptureError(f"loops {self.loops}: must be a whole number >= 0 (0 = until Ctrl-C)")
        if self.loop_gap_ns < 0:
            raise CaptureError(f"loop_gap_s {self.loop_gap_ns / 1e9}: must be >= 0")
        if self.loops == 0 and self.period_ns == 0:
            # every pass due at the same instant: an endless busy loop, not a replay
            raise CaptureError("loops 0 of frames that are all due at one instant would repeat "
                               "without pause; give loop_gap_s (e.g. 0.001)")
        missing = sorted({f.channel for f in self.frames} - set(self.targets))
        if missing:
            raise CaptureError(f"plan: no bus for channel(s) {', '.join(missing)}")

    @property
    def period_ns(self) -> int:
        """Due-time distance between repetitions."""
        return self.offsets_ns[-1] + self.loop_gap_ns

    @property
    def duration_s(self) -> float:
        return self.offsets_ns[-1] / 1e9

    @classmethod
    def build(cls, selected: Selected, targets: Mapping[str, Target], *, speed: float = 1.0,
              skip_gaps_s: float | None = None, loops: int = 1,
              loop_gap_s: float = 0.0) -> "Plan":
        if not (math.isfinite(loop_gap_s) and loop_gap_s >= 0):
            raise CaptureError(f"loop_gap_s {loop_gap_s}: must be a time >= 0 s")
        offsets = schedule_ns([f.time_ns for f in selected.frames], speed, skip_gaps_s)
        return cls(selected.frames, offsets, dict(targets), loops, round(loop_gap_s * 1e9))


@dataclass(frozen=True)
class TimingStats:
    count: int
    p50_ns: float
    p99_ns: float
    max_ns: int

    @classmethod
    def of(cls, samples, max_ns: int | None = None, count: int | None = None) -> "TimingStats":
        import numpy as np
        a = np.asarray(samples, dtype=np.int64)
        if a.size == 0:
            return cls(count or 0, math.nan, math.nan, max_ns if max_ns is not None else 0)
        p50, p99 = np.percentile(a, [50, 99])
        return cls(count if count is not None else int(a.size), float(p50), float(p99),
                   int(max_ns if max_ns is not None else a.max()))

    def describe(self) -> str:
        return (f"p50 {self.p50_ns / 1e3:.1f} us, p99 {self.p99_ns / 1e3:.1f} us, "
                f"max {self.max_ns / 1e3:.1f} us over {self.count} frames")


@dataclass
class ReplayReport:
    sent: dict[str, int]                 # capture channel -> frames sent
    failed: dict[str, int]               # capture channel -> sends that raised
    errors: dict[str, str]               # capture channel -> the first send error
    attempts: int                        # bus.send calls
    loops_done: int                      # whole repetitions
    interrupted: bool
    stopped_by: str
    duration_s: float
    timing: TimingStats                  # send instant (before bus.send) - due instant
    send_time: TimingStats               # how long bus.send took
    error_ns: array.array                # the kept samples, oldest first
    send_ns: array.array
    first_sample: int                    # attempt number of error_ns[0]
    notes: list[str] = field(default_factory=list)

    @property
    def total_sent(self) -> int:
        return sum(self.sent.values())

    @property
    def total_failed(self) -> int:
        return sum(self.failed.values())


def host_steal_ns() -> int | None:
    """CPU time this (virtual) machine's hypervisor took away, summed over CPUs (/proc/stat).

    Steal stalls every process for milliseconds, real-time priority or not;
    the replay reports how much of it fell into its run.  None if unknown.
    """
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) * 1_000_000_000 // os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def open_buses(targets: Mapping[str, Target], *, fd: bool = True) -> dict[str, can.BusABC]:
    """capture channel -> bus; one bus per distinct endpoint.  Closes all on failure."""
    by_endpoint: dict[BusEndpoint, can.BusABC] = {}
    out = {}
    try:
        for ch, t in targets.items():
            if t.endpoint not in by_endpoint:
                by_endpoint[t.endpoint] = open_bus(t.endpoint, fd=fd)
            out[ch] = by_endpoint[t.endpoint]
    except Exception:
        close_buses(by_endpoint.values())
        raise
    return out


def close_buses(buses: Iterable[can.BusABC]) -> None:
    seen = set()
    for b in buses:
        if id(b) not in seen:
            seen.add(id(b))
            b.shutdown()


class _Stop:
    """Set by SIGINT/SIGTERM (when play runs in the main thread) or by stop()."""

    def __init__(self):
        self.reason = ""

    def __bool__(self) -> bool:
        return bool(self.reason)


def play(plan: Plan, buses: Mapping[str, can.BusABC], *, spin_ns: int = DEFAULT_SPIN_US * 1000,
         on_progress: Callable[[int, int | None, int], None] | None = None,
         progress_interval_s: float = 1.0, stop: _Stop | None = None,
         handle_signals: bool = True, start_delay_ns: int = START_DELAY_NS,
         max_samples: int = MAX_TIMING_SAMPLES,
         max_busy_fraction: float | None = None) -> ReplayReport:
    """Send ``plan`` through ``buses`` (capture channel -> python-can bus).

    ``on_progress(frames_sent, frames_total or None, loop)`` is called about
    every ``progress_interval_s``, in a wait long enough not to delay a frame.
    SIGINT/SIGTERM (main thread only) or ``stop.reason = ...`` end the replay
    after the frame in flight; the report is complete either way.

    ``max_busy_fraction``: the share of every 100 ms the loop may spend awake
    (spinning, sending); past it, frames are waited for by sleeping alone for
    the rest of the window.  Default: 0.6 under SCHED_FIFO/RR, where the
    kernel's RT throttling (95 % of each second) would otherwise stop a
    dense replay for 50 ms; no limit otherwise.
    """
    if spin_ns < 0:
        raise CaptureError(f"spin_us {spin_ns / 1e3}: must be >= 0")
    if max_busy_fraction is None:
        rt = os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR)
        max_busy_fraction = RT_BUSY_FRACTION if rt else 1.0
    budget_ns = round(max(0.0, min(1.0, max_busy_fraction)) * BUSY_WINDOW_NS)
    frames, offsets = plan.frames, plan.offsets_ns
    n = len(frames)
    channels = sorted({f.channel for f in frames})
    ch_index = {c: i for i, c in enumerate(channels)}
    # everything the loop touches, ready before the first frame
    msgs = [f.to_message(channel=plan.targets[f.channel].endpoint.channel) for f in frames]
    sends = [buses[f.channel].send for f in frames]
    fch = [ch_index[f.channel] for f in frames]
    per_rep = Counter(f.channel for f in frames)
    loops, period = plan.loops, plan.period_ns
    total = n * loops if loops else None
    cap = min(max_samples, total) if total else max_samples
    err_a = array.array("q", bytes(8 * cap))
    dur_a = array.array("q", bytes(8 * cap))
    failed = [0] * len(channels)
    first_error = [""] * len(channels)
    stop = stop if stop is not None else _Stop()
    old_handlers = {}
    if handle_signals and threading.current_thread() is threading.main_thread():
        def on_signal(signum, _frame):
            stop.reason = signal.Signals(signum).name
        for s in (signal.SIGINT, signal.SIGTERM):
            old_handlers[s] = signal.signal(s, on_signal)
    perf, sleep = time.perf_counter_ns, time.sleep
    interval_ns = round(progress_interval_s * 1e9)
    poll_ns = round(STOP_POLL_S * 1e9)
    g = 0            # attempts so far (= next sample's attempt number)
    j = 0            # ring index
    mx_err = mx_dur = 0
    k = 0
    i = 0
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()      # nothing the loop touches gets scanned; no collection runs in the loop
    gc.disable()
    t_start = perf()
    t0 = t_start + start_delay_ns
    next_progress = t_start + interval_ns
    win_start, slept = t_start, 0   # the spin budget's window, and the time slept in it
    try:
        while not stop and (loops == 0 or k < loops):
            base = t0 + k * period
            for i in range(n):
                due = base + offsets[i]
                now = perf()
                if now >= next_progress + PROGRESS_FORCE_NS and on_progress is not None:
                    on_progress(g, total, k)
                    next_progress = now + interval_ns
                if now - win_start >= BUSY_WINDOW_NS:
                    win_start, slept = now, 0
                # awake (not sleeping) longer than the budget: no spinning this window
                wake = due - spin_ns if (now - win_start) - slept < budget_ns else due
                while now < wake:
                    if stop:
                        break
                    if (on_progress is not None and now >= next_progress
                            and due - now > spin_ns + PROGRESS_SLACK_NS):
                        on_progress(g, total, k)
                        next_progress = now + interval_ns
                        now = perf()
                        continue
                    left = wake - now
                    sleep((left if left < poll_ns else poll_ns) * 1e-9)
                    t = perf()
                    slept += t - now
                    now = t
                if stop:
                    break
                t = perf()
                while t < due:
                    t = perf()
                try:
                    sends[i](msgs[i])
                except (can.CanError, OSError, ValueError) as exc:
                    c = fch[i]
                    failed[c] += 1
                    if not first_error[c]:
                        first_error[c] = f"{frames[i].describe()}: {type(exc).__name__}: {exc}"
                d = perf() - t
                e = t - due
                err_a[j] = e
                dur_a[j] = d
                if e > mx_err:
                    mx_err = e
                if d > mx_dur:
                    mx_dur = d
                g += 1
                j += 1
                if j == cap:
                    j = 0
            else:
                k += 1
                continue
            break
    finally:
        t_end = perf()
        if gc_was_enabled:
            gc.enable()
        gc.unfreeze()
        for s, h in old_handlers.items():
            signal.signal(s, h)
    done_in_partial = g - k * n     # attempts in the unfinished repetition
    attempts_per_ch = {c: per_rep[c] * k for c in channels}
    for f in frames[:done_in_partial]:
        attempts_per_ch[f.channel] += 1
    fails = {c: failed[ch_index[c]] for c in channels}
    kept = min(g, cap)
    if g > cap:      # the ring wrapped: oldest sample is at j
        err_kept = err_a[j:] + err_a[:j]
        dur_kept = dur_a[j:] + dur_a[:j]
    else:
        err_kept, dur_kept = err_a[:kept], dur_a[:kept]
    finished = loops != 0 and k >= loops
    return ReplayReport(
        sent={c: attempts_per_ch[c] - fails[c] for c in channels}, failed=fails,
        errors={c: first_error[ch_index[c]] for c in channels if first_error[ch_index[c]]},
        attempts=g, loops_done=k, interrupted=not finished,
        stopped_by="end of capture" if finished else (stop.reason or "error"),
        duration_s=(t_end - t_start) / 1e9,
        timing=TimingStats.of(err_kept, mx_err, g), send_time=TimingStats.of(dur_kept, mx_dur, g),
        error_ns=err_kept, send_ns=dur_kept, first_sample=g - kept)


def write_timing_csv(path, plan: Plan, report: ReplayReport) -> None:
    """One line per kept sample: loop, index, channel, id, due offset, error, send time (ns)."""
    n = len(plan.frames)
    with open(path, "w") as f:
        f.write("loop,index,channel,arbitration_id,due_offset_ns,error_ns,send_ns\n")
        for s, (e, d) in enumerate(zip(report.error_ns, report.send_ns)):
            a = report.first_sample + s
            k, i = divmod(a, n)
            fr = plan.frames[i]
            f.write(f"{k},{i},{fr.channel},0x{fr.arbitration_id:03X},"
                    f"{k * plan.period_ns + plan.offsets_ns[i]},{e},{d}\n")
