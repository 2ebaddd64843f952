"""`robot-emu capture info|plot IN.mcap`: what a capture holds, and its joint signals.

``info``: duration, frames per channel and per COB-ID (frame, node, sender),
frames/s, bus load (the worst-case bus time of every frame, robot_bus.bustime,
over the duration), the recorder's interface drops and rejected frames, the
configuration the capture carries (metadata ``robot_emu.capture``, attachment
``run_config.json``), topics with message counts and attachments.  Works on a
rotated set (by its base name) and on a truncated file (a killed recorder):
then it says so and counts what was recovered.

``plot``: a PNG of the decoded joint signals per axis: link position q2 and
set-point q2d, the tracking error, joint torque tau and motor torque command
tau_m.  From the decoded topics (robot_bus.capture.decoded) if the capture has
them, else decoded from the raw frames on the fly with the same decoder.
"""
from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from robot_bus import protocol as p
from robot_bus.bustime import BusBudgetError, BusTiming, frame_time_s
from robot_bus.capture import (ATTACHMENT_RUN_CONFIG, META_CAPTURE, META_RECORDER, CaptureError)
from robot_bus.capture.decoded import (BUS_STATS_TOPIC, DEFAULT_PERIOD_S, JOINT_STATES_TOPIC,
                                       JOINT_STATUS_TOPIC, MOTOR_STATES_TOPIC, ROLES,
                                       SET_POINTS_TOPIC, CycleDecoder)
from robot_bus.capture.frames import FD_LENGTHS, error_classes
from robot_bus.capture.plugin import ProtocolIds
from robot_bus.capture.reader import Capture
from robot_emu.commands import HelpFormatter
from robot_emu.config import ConfigError, axes_argument

NOT_CLEAN = "unknown: recording did not end cleanly"
_SENDER = {"NMT": "robot controller", "SYNC": "robot controller", "COMMAND": "robot controller",
           "SDO_REQUEST": "robot controller", "SENSORS": "plant"}


def add_parser(subparsers) -> None:
    p_ = subparsers.add_parser(
        "capture", help="inspect a capture: info (frames, load, drops, configuration), plot",
        description="Inspect an MCAP capture (robot-emu record / launch --record, or any "
                    "capture of ROS 2 CAN frames): `info` summarizes it, `plot` draws its "
                    "joint signals. A rotated set opens by its base name (run.mcap for "
                    "run_000.mcap, run_001.mcap ...); a truncated file (killed recorder) is "
                    "read up to its last whole chunk and reported as truncated.")
    sub = p_.add_subparsers(dest="capture_command", metavar="ACTION", required=True)
    i = sub.add_parser(
        "info", help="duration, frames per channel and COB-ID, bus load, drops, configuration",
        description="Summarize a capture: duration, frames per channel and per COB-ID with "
                    "frame name and node, frames/s, bus load per channel (worst-case bus time "
                    "of the frames, robot_bus.bustime, over the duration), the recorder's "
                    "interface drops and rejected frames, the configuration it carries, "
                    "topics with message counts, attachments.",
        formatter_class=HelpFormatter)
    i.add_argument("capture", metavar="IN.mcap", help="capture file, or a rotated set's base name")
    i.add_argument("--json", action="store_true", help="machine-readable JSON on stdout")
    i.add_argument("--bitrate", type=int, default=BusTiming.nominal_bitrate_bps,
                   help="arbitration (and classic) bit rate for the bus load, bit/s")
    i.add_argument("--data-bitrate", type=int, default=BusTiming.data_bitrate_bps,
                   help="CAN FD data bit rate (frames with BRS) for the bus load, bit/s")
    i.set_defaults(run=run_info)
    pl = sub.add_parser(
        "plot", help="PNG of the decoded joint signals per axis",
        description="Plot per axis the link position q2 and the set-point q2d (rad), the "
                    "tracking error q2d - q2 (mrad), the joint torque tau and the motor "
                    "torque command tau_m (N m), from the capture's decoded topics, or "
                    "decoded from its raw frames when it has none.",
        formatter_class=HelpFormatter)
    pl.add_argument("capture", metavar="IN.mcap", help="capture file, or a rotated set's base name")
    pl.add_argument("-o", "--out", metavar="OUT.png",
                    help="PNG to write (default: next to the input, IN.png)")
    pl.add_argument("--axes", metavar="N[,N...]", help="axes 1..7 to plot (default: all)")
    pl.add_argument("--decode", action="store_true",
                    help="decode the raw frames even if the capture has decoded topics")
    pl.set_defaults(run=run_plot)


# --- opening -------------------------------------------------------------------------

def open_capture(path: str | Path) -> Capture:
    """A Capture; a missing file, a file that is not MCAP and damage the reader cannot
    step over are CaptureErrors that name the file (robot_bus.capture.reader)."""
    path = Path(path)
    if path.is_dir():
        raise CaptureError(f"{path} is a directory, not a capture (give an .mcap file)")
    return Capture(path)


def print_warnings(cap: Capture) -> None:
    """What the reader stepped over, one ``warning:`` line each on stderr."""
    for line in cap.warnings():
        print(f"warning: {line}", file=sys.stderr)


def capture_roles(cap: Capture) -> dict[str, str]:
    """Channel -> role from the capture's own metadata (empty when it has none)."""
    try:
        channels = json.loads(cap.metadata.get(META_CAPTURE, {}).get("channels", "{}"))
    except (json.JSONDecodeError, TypeError):
        return {}
    return {name: v.get("role") for name, v in channels.items()
            if isinstance(v, dict) and v.get("role") in ROLES}


def run_config_of(cap: Capture) -> dict | None:
    try:
        return cap.json_attachment(ATTACHMENT_RUN_CONFIG)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None


def _json_field(values: dict, key: str):
    try:
        return json.loads(values[key])
    except (KeyError, json.JSONDecodeError, TypeError):
        return None


# --- info ----------------------------------------------------------------------------

def frame_label(arbitration_id: int, extended: bool = False) -> tuple[str, str, str]:
    """(message name as the DBC calls it, node, sender) of a COB-ID; unknown ids as such."""
    if extended:
        return "unknown (extended id)", "-", "-"
    try:
        kind = p.classify(arbitration_id)
    except p.UnknownFrameError:
        return "unknown", "-", "-"
    n = kind.node_id
    if n is None:
        return kind.name, "all", _SENDER.get(kind.name, "robot controller")
    node = ("robot controller" if n == p.CONTROLLER_NODE_ID else "plant" if n == p.PLANT_NODE_ID
            else f"joint {n}")
    suffix = "CONTROLLER" if n == p.CONTROLLER_NODE_ID else "PLANT" if n == p.PLANT_NODE_ID else n
    return f"{kind.name}_{suffix}", node, _SENDER.get(kind.name, node)


class _WireTime:
    """Worst-case bus time of one frame (robot_bus.bustime), cached per shape."""

    def __init__(self, nominal_bps: int, data_bps: int):
        try:
            self.brs = BusTiming(nominal_bps, data_bps)
            self.no_brs = BusTiming(nominal_bps, data_bps, brs=False)
        except BusBudgetError as exc:
            raise ConfigError(f"--bitrate / --data-bitrate: {exc}") from exc
        self._cache: dict[tuple, float] = {}

    def __call__(self, n: int, is_fd: bool, brs: bool, extended: bool) -> float:
        key = (n, is_fd, brs, extended)
        t = self._cache.get(key)
        if t is None:
            if is_fd:     # a length no controller sends counts as the next one that exists
                n = next((x for x in FD_LENGTHS if x >= n), 64)
            else:
                n = min(n, 8)
            timing = self.brs if (brs or not is_fd) else self.no_brs
            t = self._cache[key] = frame_time_s(n, timing, fd=is_fd, extended=extended)
        return t


def capture_info(path: str | Path, *, bitrate_bps: int = BusTiming.nominal_bitrate_bps,
                 data_bitrate_bps: int = BusTiming.data_bitrate_bps) -> dict:
    """Everything `capture info` prints, as plain data (the --json output)."""
    cap = open_capture(path)
    wire = _WireTime(bitrate_bps, data_bitrate_bps)
    roles = capture_roles(cap)
    meta = cap.metadata
    capture_meta = meta.get(META_CAPTURE, {})
    channels_meta = _json_field(capture_meta, "channels") or {}
    per_id: dict[str, Counter] = {}
    protocol = ProtocolIds()
    bus_time_s: Counter = Counter()
    payload: Counter = Counter()
    kinds: dict[str, Counter] = {}
    first = last = None
    total = 0
    for f in cap.frames():
        ch = f.channel
        ids = per_id.get(ch)
        if ids is None:
            ids = per_id[ch] = Counter()
            kinds[ch] = Counter()
        ids[(f.arbitration_id, f.is_extended,
             "error" if f.is_error else "remote" if f.is_remote else "data")] += 1
        protocol.see(f)
        kinds[ch]["fd" if f.is_fd else "classic"] += 1
        kinds[ch]["rx" if f.is_rx else "tx"] += 1
        bus_time_s[ch] += wire(len(f.data), f.is_fd, f.bitrate_switch, f.is_extended)
        payload[ch] += len(f.data)
        t = f.time_ns
        first = t if first is None or t < first else first
        last = t if last is None or t > last else last
        total += 1
    duration_s = (last - first) / 1e9 if total else 0.0

    def rate(n):
        return n / duration_s if duration_s > 0 else None

    channels = {}
    for ch in sorted(per_id):
        ids = per_id[ch]
        n = sum(ids.values())
        rows = []
        for (ident, ext, what), count in sorted(ids.items()):
            if what == "error":
                name, node, sender = f"error frame ({error_classes(ident)})", "-", "-"
            elif what == "remote":
                name, node, sender = "remote frame (none in this protocol)", "-", "-"
            elif not ext and ident not in protocol.ids[ch]:
                name, node, sender = frame_label(ident, ext)
                if name != "unknown":     # the protocol's ID, but no frame decodes as it
                    name, node, sender = f"unknown (not {name}: none decodes as it)", "-", "-"
            else:
                name, node, sender = frame_label(ident, ext)
            rows.append({"id": f"0x{ident:08x}" if ext or what == "error" else f"0x{ident:03x}",
                         "message": name, "node": node, "sender": sender, "frames": count,
                         "frames_per_s": rate(count)})
        info_meta = channels_meta.get(ch, {}) if isinstance(channels_meta, dict) else {}
        channels[ch] = {"role": roles.get(ch), "interface": info_meta.get("interface"),
                        "bus_channel": info_meta.get("channel"), "frames": n,
                        "fd_frames": kinds[ch]["fd"], "classic_frames": kinds[ch]["classic"],
                        "received": kinds[ch]["rx"], "sent_by_capturer": kinds[ch]["tx"],
                        "payload_bytes": payload[ch], "frames_per_s": rate(n),
                        "bus_time_s": bus_time_s[ch],
                        "bus_load": bus_time_s[ch] / duration_s if duration_s > 0 else None,
                        "ids": rows}
    rec = meta.get(META_RECORDER)
    if rec is not None:
        recorder = {"clean": True, "frames": _json_field(rec, "frames"),
                    "interface_drops": _json_field(rec, "interface_drops"),
                    "rejected": int(rec["rejected"]) if str(rec.get("rejected", "")).isdigit()
                    else None,
                    "duration_s": float(rec["duration_s"]) if "duration_s" in rec else None,
                    "stopped_by": rec.get("stopped_by")}
    else:
        recorder = {"clean": False, "frames": None, "interface_drops": NOT_CLEAN,
                    "rejected": NOT_CLEAN, "duration_s": None, "stopped_by": None}
    rc = run_config_of(cap)
    run_config = None
    if isinstance(rc, dict):
        scenario = rc.get("scenario") or {}
        period = rc.get("period_s")
        dur = scenario.get("duration_s")
        run_config = {"pacing": rc.get("pacing"), "variant": scenario.get("variant"),
                      "duration_s": dur, "period_s": period,
                      "n_cycles": (int(round(dur / period)) if isinstance(dur, (int, float))
                                   and isinstance(period, (int, float)) and period > 0 else None),
                      "gains": rc.get("gains") or "default (robot_emu's design for the model)",
                      "urdf": rc.get("urdf") or "default (lwr7)",
                      "drives": rc.get("drives") or "default",
                      "bus_interface": (rc.get("bus") or {}).get("interface"),
                      "friction": scenario.get("friction"),
                      "sensor_noise": scenario.get("sensor_noise"),
                      "gain_changes": len(scenario.get("gain_changes") or [])}
    files = []
    truncated = set(cap.truncated_files)
    for f in cap.files:
        files.append({"path": str(f), "bytes": f.stat().st_size, "truncated": f in truncated})
    attachments = []
    for name in cap.attachment_names():
        data = cap.attachment(name) or b""
        attachments.append({"name": name, "bytes": len(data)})
    topics = {t: {"schema": s, "messages": n} for t, (s, n) in cap.topic_counts().items()}
    origin = first if first is not None else cap.start_ns
    damage = cap.damage
    return {
        "path": str(path), "files": files, "truncated": cap.truncated,
        "recovered": ({"frames": total, "messages": sum(v["messages"] for v in topics.values()),
                       "until_s": duration_s} if cap.truncated else None),
        "damaged": ({"frames_lost": cap.frames_lost,
                     "parts": [d.to_json(origin) for d in damage],
                     "warnings": cap.warnings()} if damage or cap.warnings() else None),
        "start_ns": first, "end_ns": last, "duration_s": duration_s, "frames": total,
        "frames_per_s": rate(total),
        "timing": {"nominal_bitrate_bps": bitrate_bps, "data_bitrate_bps": data_bitrate_bps},
        "channels": channels, "recorder": recorder,
        "configuration": {"software_version": capture_meta.get("software_version"),
                          "protocol_version": capture_meta.get("protocol_version"),
                          "host": capture_meta.get("host"),
                          "started_at_ns": capture_meta.get("started_at_ns"),
                          "fd": capture_meta.get("fd"), "channels": channels_meta or None,
                          "run_config": run_config},
        "topics": topics, "attachments": attachments,
    }


def _num(v, fmt="{:.0f}") -> str:
    return "-" if v is None else fmt.format(v)


def _size(n: int) -> str:
    for unit, div in (("MB", 1e6), ("kB", 1e3)):
        if n >= div:
            return f"{n / div:.1f} {unit}"
    return f"{n} B"


def format_info(info: dict) -> str:
    lines = []
    files = info["files"]
    size = sum(f["bytes"] for f in files)
    state = "TRUNCATED (recording did not end cleanly)" if info["truncated"] else "complete"
    damaged = info.get("damaged")
    if damaged:
        lost = damaged["frames_lost"]
        state += (", DAMAGED (" + ("an unknown number of" if lost is None else str(lost))
                  + " frames lost)")
    lines.append(f"capture {info['path']}: {len(files)} file{'s' if len(files) != 1 else ''}, "
                 f"{_size(size)}, {state}")
    if len(files) > 1 or info["truncated"]:
        for f in files:
            lines.append(f"  {f['path']}  {_size(f['bytes'])}"
                         f"{'  truncated' if f['truncated'] else ''}")
    if info["truncated"]:
        r = info["recovered"]
        lines.append(f"  recovered: {r['frames']} frames, {r['messages']} messages in all, "
                     f"up to {r['until_s']:.3f} s after the first frame")
    for line in (damaged or {}).get("warnings", []):
        lines.append(f"  damaged: {line}")
    lines.append(f"duration {info['duration_s']:.3f} s: {info['frames']} frames, "
                 f"{_num(info['frames_per_s'])} frames/s")
    t = info["timing"]
    timing = BusTiming(t["nominal_bitrate_bps"], t["data_bitrate_bps"]).describe()
    for name, ch in info["channels"].items():
        load = "-" if ch["bus_load"] is None else f"{100 * ch['bus_load']:.1f} %"
        where = ", ".join(x for x in (f"role {ch['role']}" if ch["role"] else "role unknown",
                                      ch["interface"] and f"{ch['interface']} {ch['bus_channel']}")
                          if x)
        lines.append("")
        sent = ch["sent_by_capturer"]
        lines.append(f"channel {name} ({where}): {ch['frames']} frames "
                     f"({ch['fd_frames']} FD, {ch['classic_frames']} classic"
                     f"{f', {sent} sent by the capturer' if sent else ''}), "
                     f"{_num(ch['frames_per_s'])} frames/s, bus load {load} "
                     f"(worst case, {timing})")
        lines.append(f"  {'COB-ID':<10} {'message':<22} {'node':<17} {'sender':<17} "
                     f"{'frames':>8} {'frames/s':>9}")
        for row in ch["ids"]:
            lines.append(f"  {row['id']:<10} {row['message']:<22} {row['node']:<17} "
                         f"{row['sender']:<17} {row['frames']:>8} {_num(row['frames_per_s']):>9}")
    rec = info["recorder"]
    lines.append("")
    if rec["clean"]:
        drops = rec["interface_drops"]
        drops_text = (", ".join(f"{k} {v}" for k, v in drops.items()) if isinstance(drops, dict)
                      else str(drops))
        lines.append(f"recorder: interface drops {drops_text or 'none'}; rejected "
                     f"{_num(rec['rejected'])}; stopped by {rec['stopped_by'] or '-'}"
                     f" after {_num(rec['duration_s'], '{:.2f}')} s")
    else:
        lines.append(f"recorder: interface drops and rejected frames {NOT_CLEAN}")
    cfg = info["configuration"]
    lines.append(f"configuration: robot-emu {cfg['software_version'] or '?'}, protocol "
                 f"{cfg['protocol_version'] or '?'}, host {cfg['host'] or '?'}, "
                 f"CAN FD {cfg['fd'] or '?'}")
    rc = cfg["run_config"]
    if rc:
        period = rc["period_s"]
        lines.append(f"  run: pacing {rc['pacing']}, kernel variant {rc['variant']}, duration "
                     f"{_num(rc['duration_s'], '{:g}')} s = {_num(rc['n_cycles'])} cycles of "
                     f"{_num(period * 1e3 if period else None, '{:g}')} ms, bus "
                     f"{rc['bus_interface']}")
        lines.append(f"  model {rc['urdf']}, drives {rc['drives']}, gains {rc['gains']}, "
                     f"friction {rc['friction']}, sensor noise {rc['sensor_noise']}, "
                     f"{rc['gain_changes']} gain changes")
    else:
        lines.append(f"  no {ATTACHMENT_RUN_CONFIG} attached (recorded without a run "
                     f"configuration)")
    lines.append("")
    lines.append("topics:")
    width = max((len(t) for t in info["topics"]), default=10)
    for topic, v in info["topics"].items():
        lines.append(f"  {topic:<{width}}  {v['schema']:<36} {v['messages']:>8}")
    lines.append("attachments: " + (", ".join(f"{a['name']} ({_size(a['bytes'])})"
                                              for a in info["attachments"]) or "none"))
    return "\n".join(lines)


def run_info(args) -> int:
    info = capture_info(args.capture, bitrate_bps=args.bitrate,
                        data_bitrate_bps=args.data_bitrate)
    for line in (info["damaged"] or {}).get("warnings", []):
        print(f"warning: {line}", file=sys.stderr)
    if args.json:
        json.dump(info, sys.stdout, indent=1)
        print()
    else:
        print(format_info(info))
    return 0


# --- plot ----------------------------------------------------------------------------

def _get(m, name):
    return m[name] if isinstance(m, dict) else getattr(m, name)


def joint_signals(cap: Capture, *, decode: bool = False) -> dict:
    """The joint signals per cycle: {"source", "period_s", "cycles": bool, "q2", "tau",
    "tau_m", "q2d": (x, values [n, 7])} (absent signals are missing).

    x is the cycle number when the capture's bus statistics give it (every
    decoded message of a cycle and bus carries that cycle's time), else the
    receive time in ns.  A lockstep run's receive times are the host's pace,
    not the emulated time; cycle x period is.
    """
    topics = cap.topic_counts()
    wanted = (JOINT_STATES_TOPIC, MOTOR_STATES_TOPIC, JOINT_STATUS_TOPIC, SET_POINTS_TOPIC,
              BUS_STATS_TOPIC)
    have = [t for t in wanted if topics.get(t, ("", 0))[1] > 0]
    rc = run_config_of(cap)
    period = rc.get("period_s") if isinstance(rc, dict) else None
    period = period if isinstance(period, (int, float)) and period > 0 else DEFAULT_PERIOD_S
    if any(t != BUS_STATS_TOPIC for t in have) and not decode:
        messages = cap.decoded(have)
        source = "decoded topics"
    else:
        decoder = CycleDecoder(capture_roles(cap), period_s=period)

        def on_the_fly():
            for f in cap.frames():
                for topic, _ty, t, m in decoder.feed(f):
                    yield topic, t, m
            for topic, _ty, t, m in decoder.finish():
                yield topic, t, m
        messages = on_the_fly()
        source = "raw frames, decoded"
    rows: dict[str, list] = {t: [] for t in wanted}
    cycle_at: dict[int, int] = {}
    for topic, t, m in messages:
        if topic == BUS_STATS_TOPIC:
            cycle_at[t] = _get(m, "cycle")
        elif topic == SET_POINTS_TOPIC:
            rows[topic].append((t, list(_get(m, "q2d_rad")), _get(m, "cycle")))
        elif topic in rows:
            rows[topic].append((t, list(_get(m, "position")), list(_get(m, "effort"))))
    by_cycle = bool(cycle_at) and all(r[0] in cycle_at for topic, items in rows.items()
                                      if topic != SET_POINTS_TOPIC for r in items)
    out = {"source": source, "period_s": period, "cycles": by_cycle}

    def arrays(items, column):
        items = sorted(items, key=lambda r: r[0])
        x = [cycle_at[r[0]] if by_cycle else r[0] for r in items]
        return (np.array(x, dtype=np.int64),
                np.array([r[column] for r in items], dtype=float).reshape(len(items), -1))
    if rows[JOINT_STATES_TOPIC]:
        out["q2"] = arrays(rows[JOINT_STATES_TOPIC], 1)
        out["tau"] = arrays(rows[JOINT_STATES_TOPIC], 2)
    elif rows[JOINT_STATUS_TOPIC]:       # only the robot bus: the joints' own STATUS
        out["q2"] = arrays(rows[JOINT_STATUS_TOPIC], 1)
        out["tau"] = arrays(rows[JOINT_STATUS_TOPIC], 2)
        out["source"] += "; q2, tau from STATUS (no plant bus)"
    if rows[MOTOR_STATES_TOPIC]:
        out["tau_m"] = arrays(rows[MOTOR_STATES_TOPIC], 2)
    if rows[SET_POINTS_TOPIC]:
        items = sorted(rows[SET_POINTS_TOPIC], key=lambda r: r[0])
        x = [r[2] if by_cycle else r[0] for r in items]     # SetPoints carry their cycle
        out["q2d"] = (np.array(x, dtype=np.int64),
                      np.array([r[1] for r in items], dtype=float).reshape(len(items), -1))
    return out


def tracking_error(q2, q2d, by_cycle: bool):
    """q2d - q2 at each q2 sample: the set-point of the same cycle; by receive time,
    the latest one sent by then (a cycle's SENSORS follow its SYNC and COMMAND)."""
    x, v = q2
    xs, vs = q2d
    err = np.full_like(v, np.nan)
    if by_cycle:
        pos = {int(c): i for i, c in enumerate(xs)}
        for i, c in enumerate(x.tolist()):
            j = pos.get(c)
            if j is not None:
                err[i] = vs[j] - v[i]
        return x, err
    idx = np.searchsorted(xs, x, side="right") - 1
    ok = idx >= 0
    err[ok] = vs[idx[ok]] - v[ok]
    return x, err


def plot_capture(path: str | Path, out: str | Path | None = None, axes=None, *,
                 decode: bool = False) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cap = open_capture(path)
    print_warnings(cap)
    sig = joint_signals(cap, decode=decode)
    if "q2" not in sig and "q2d" not in sig:
        raise CaptureError(f"{path}: no joint signals to plot (no decoded joint topics, and no "
                           f"SENSORS, STATUS or COMMAND frames among its raw frames)")
    axes = list(range(p.N_AXES)) if axes is None else list(axes)
    series = [sig[k] for k in ("q2", "tau", "tau_m", "q2d") if k in sig]
    by_cycle, period = sig["cycles"], sig["period_s"]
    x0 = 0 if by_cycle else min(int(x[0]) for x, _v in series if len(x))

    def t_s(x):
        return x * period if by_cycle else (x - x0) / 1e9
    err = (tracking_error(sig["q2"], sig["q2d"], by_cycle) if "q2" in sig and "q2d" in sig
           else None)
    n_cols = 3 if err is not None else 2
    fig, grid = plt.subplots(len(axes), n_cols, figsize=(4.6 * n_cols, 1.9 * len(axes) + 0.9),
                             sharex=True, squeeze=False)
    for row, a in zip(grid, axes):
        pos, torque = row[0], row[-1]
        if "q2d" in sig:
            pos.plot(t_s(sig["q2d"][0]), sig["q2d"][1][:, a], "k--", lw=1.0, label="q2d")
        if "q2" in sig:
            pos.plot(t_s(sig["q2"][0]), sig["q2"][1][:, a], "C0", lw=1.2, label="q2")
        pos.set_ylabel(f"axis {a + 1}\nposition (rad)")
        if err is not None:
            row[1].plot(t_s(err[0]), 1e3 * err[1][:, a], "C1", lw=1.0, label="q2d - q2")
            row[1].set_ylabel("tracking error (mrad)")
        if "tau_m" in sig:
            torque.plot(t_s(sig["tau_m"][0]), sig["tau_m"][1][:, a], "C3", lw=0.9, label="tau_m")
        if "tau" in sig:
            torque.plot(t_s(sig["tau"][0]), sig["tau"][1][:, a], "C2", lw=1.2, label="tau")
        torque.set_ylabel("torque (N m)")
        for ax in row:
            ax.grid(True, alpha=0.3)
            ax.ticklabel_format(axis="y", useOffset=False)   # rad as they are, no "-1.047 +"
    for ax in grid[0]:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize=8)
    for ax in grid[-1]:
        ax.set_xlabel(f"time = cycle x {period * 1e3:g} ms (s)" if by_cycle
                      else "receive time since the first message (s)")
    rc = run_config_of(cap)
    what = ""
    if isinstance(rc, dict):
        what = (f", {rc.get('pacing')}, kernel {(rc.get('scenario') or {}).get('variant')}")
    trunc = ", truncated" if cap.truncated else ""
    height_in = fig.get_figheight()
    fig.suptitle(f"capture {Path(path).name}{what}{trunc}: joint signals ({sig['source']})",
                 y=1 - 0.08 / height_in, va="top")
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.32 / height_in))   # the title's own 0.32 in
    out = Path(out) if out is not None else Path(path).with_suffix(".png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def run_plot(args) -> int:
    axes = axes_argument(args.axes, p.N_AXES) if args.axes else None
    out = plot_capture(args.capture, args.out, axes, decode=args.decode)
    print(f"wrote {out}")
    return 0
