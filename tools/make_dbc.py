#!/usr/bin/env python3
"""Generate robot_bus/data/robot_bus.dbc, the tables of docs/protocol.md and
c_kernels/frame_layout.h.

Everything comes from the frame table robot_bus.frames (COB-IDs, layouts,
scales, enumerations, buses, senders), robot_bus.protocol (the SDO object
dictionary) and robot_bus.bustime (the budget tables), so the DBC, the
document and the C side's offsets cannot drift from the code.  The DBC is built as cantools Message
and Signal objects and written by cantools (``Database.as_dbc_string``, which
knows the CAN FD attributes); tests/test_protocol.py checks that cantools
decodes every frame exactly as the codec does.

    python tools/make_dbc.py            write the three files
    python tools/make_dbc.py --check    exit 1 if one is out of date

The document's generated parts sit between ``<!-- BEGIN generated: NAME -->``
and ``<!-- END generated: NAME -->``; the prose around them is hand-written.
"""
from __future__ import annotations

import argparse
import re
import sys
from dataclasses import dataclass
from decimal import Decimal
from enum import IntFlag
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from robot_bus import bustime  # noqa: E402
from robot_bus import protocol as p  # noqa: E402
from robot_bus.frames import (KERNEL_FLAGS, LAYOUTS, SDO_DATA, SDO_SPECIFIERS,  # noqa: E402
                              SERVICE_NODE_IDS, Field, Layout)

DBC_PATH = ROOT / "robot_bus" / "data" / "robot_bus.dbc"
DOC_PATH = ROOT / "docs" / "protocol.md"
C_HEADER_PATH = ROOT / "c_kernels" / "frame_layout.h"

# --- nodes ---------------------------------------------------------------------------
CONTROLLER = "CONTROLLER"
PLANT = "PLANT"
JOINTS = tuple(f"JOINT_{n}" for n in p.JOINT_NODE_IDS)
NODE_NAME = {**{n: f"JOINT_{n}" for n in p.JOINT_NODE_IDS},
             p.CONTROLLER_NODE_ID: CONTROLLER, p.PLANT_NODE_ID: PLANT}
NODE_SUFFIX = {**{n: str(n) for n in p.JOINT_NODE_IDS},
               p.CONTROLLER_NODE_ID: "CONTROLLER", p.PLANT_NODE_ID: "PLANT"}
NO_NODE = "Vector__XXX"


# --- messages ------------------------------------------------------------------------

@dataclass(frozen=True)
class Message:
    frame_id: int
    name: str
    layout: Layout
    sender: str
    receivers: tuple[str, ...]
    comment: str
    cycle_ms: int = 0
    node_id: int | None = None

    @property
    def fd(self) -> bool:
        return self.layout.fd


def messages() -> list[Message]:
    everyone_but_controller = JOINTS + (PLANT,)
    out = [
        Message(p.NMT_ID, "NMT", LAYOUTS["NMT"], CONTROLLER, everyone_but_controller,
                "NMT node control (CiA 301)"),
        Message(p.SYNC_ID, "SYNC", LAYOUTS["SYNC"], CONTROLLER, everyone_but_controller,
                "starts cycle k", 1),
        Message(p.COMMAND_ID, "COMMAND", LAYOUTS["COMMAND"], CONTROLLER, JOINTS,
                "set-points of all axes for cycle k", 1),
    ]
    for n in SERVICE_NODE_IDS:
        node, sfx = NODE_NAME[n], NODE_SUFFIX[n]
        others = tuple(x for x in (CONTROLLER,) + JOINTS + (PLANT,) if x != node)
        emcy_layout = LAYOUTS["EMCY"]
        out.append(Message(p.EMCY_BASE + n, f"EMCY_{sfx}", emcy_layout, node, others,
                           f"emergency of node 0x{n:02x}", node_id=n))
        out.append(Message(p.HEARTBEAT_BASE + n, f"HEARTBEAT_{sfx}", LAYOUTS["HEARTBEAT"], node,
                           others, f"heartbeat of node 0x{n:02x}", node_id=n))
        if n not in LAYOUTS["SDO_REQUEST"].node_ids:
            continue                      # the SDO servers: the joint DSPs
        out.append(Message(p.SDO_REQUEST_BASE + n, f"SDO_REQUEST_{sfx}", LAYOUTS["SDO_REQUEST"],
                           CONTROLLER, (node,), f"SDO request to node 0x{n:02x}", node_id=n))
        out.append(Message(p.SDO_RESPONSE_BASE + n, f"SDO_RESPONSE_{sfx}",
                           LAYOUTS["SDO_RESPONSE"], node, (CONTROLLER,),
                           f"SDO response of node 0x{n:02x}", node_id=n))
    for n in p.JOINT_NODE_IDS:
        joint = NODE_NAME[n]
        out.append(Message(p.STATUS_BASE + n, f"STATUS_{n}", LAYOUTS["STATUS"], joint,
                           (CONTROLLER,), f"status of joint {n} for cycle k", 1, n))
        out.append(Message(p.SENSORS_BASE + n, f"SENSORS_{n}", LAYOUTS["SENSORS"], PLANT,
                           (joint,), f"sensors of axis {n} at t_k (plant bus)", 1, n))
        out.append(Message(p.MOTOR_TORQUE_BASE + n, f"MOTOR_TORQUE_{n}", LAYOUTS["MOTOR_TORQUE"],
                           joint, (PLANT,), f"motor torque of axis {n} for cycle k (plant bus)",
                           1, n))
    out.sort(key=lambda m: m.frame_id)
    return out


# --- DBC text ------------------------------------------------------------------------

def _num(x) -> str:
    """A number as the DBC text that parses back to exactly the same float."""
    f = float(x)
    if f.is_integer() and abs(f) < 2 ** 53:
        return str(int(f))
    return repr(f)


def _choices_of(f: Field, m: Message):
    if f.choices is not None:
        return [(int(e), e.name) for e in f.choices]
    if f.name == "node_state" and m.node_id in p.JOINT_NODE_IDS:
        return [(int(e), e.name) for e in p.JointState]
    if f.multiplexer:
        return [(v, name) for v, name, _ in SDO_SPECIFIERS]
    return None


@dataclass(frozen=True)
class Signal:
    name: str
    start: int
    length: int
    signed: bool
    scale: float
    minimum: float
    maximum: float
    unit: str
    comment: str
    choices: list | None
    mux: str = ""             # "M" or "m<value>"


def _signals(m: Message) -> list[Signal]:
    out = []
    offset = 0
    for f in m.layout.fields:
        start = 8 * offset
        offset += f.size
        if f.reserved:
            continue
        if f.bits:
            for b in f.bits:
                out.append(Signal(b.name, start + b.bit, 1, False, 1, 0, 1, "", b.doc, None))
            continue
        if f.code == "4s":
            for mux_value, data in SDO_DATA:
                lo, hi = data.raw_limits()
                out.append(Signal(data.name, start, 8 * data.size, False, 1, lo, hi, "",
                                  data.doc, _choices_of(data, m), f"m{mux_value}"))
            continue
        lo, hi = f.raw_limits()
        choices = _choices_of(f, m)
        doc = f.doc
        if f.name == "node_state" and choices is None:
            doc = "the sender's own state byte"
        if f.invalid_raw is not None:
            doc += (f"; raw {f.invalid_raw} ({_num(f.invalid_raw * f.scale)} {f.unit}): invalid "
                    f"reading; raw +-{hi}: saturated, beyond the range")
        elif f.role == "command":
            doc += f"; a command: raw {lo}..{hi}"
        out.append(Signal(f.name, start, 8 * f.size, f.signed, f.scale, lo * f.scale,
                          hi * f.scale, f.unit, doc, choices, "M" if f.multiplexer else ""))
    return out


def _attribute(name: str, default, kind: str | None, type_name: str, **more):
    from cantools.database.can.formats.dbc import DbcAttributeDefinition
    return DbcAttributeDefinition(name, default_value=default, kind=kind, type_name=type_name,
                                  **more)


def build_database():
    """The robot bus as a cantools Database, built from the frame table."""
    from collections import OrderedDict

    from cantools.database.can import Database, Node
    from cantools.database.can import Message as CanMessage
    from cantools.database.can import Signal as CanSignal
    from cantools.database.can.formats.dbc import DbcAttribute, DbcSpecifics
    from cantools.database.conversion import BaseConversion

    bus_type = _attribute("BusType", "CAN FD", None, "STRING")
    db_name = _attribute("DBName", "", None, "STRING")
    brs = _attribute("CANFD_BRS", "0", "BO_", "ENUM", choices=["0", "1"])
    definitions = OrderedDict(BusType=bus_type, DBName=db_name, CANFD_BRS=brs)
    attributes = OrderedDict(BusType=DbcAttribute("CAN FD", bus_type),
                             DBName=DbcAttribute("robot_bus", db_name))
    nodes = []
    for n, name in NODE_NAME.items():
        what = "robot controller (bus master)" if name == CONTROLLER else (
            "plant (flexible-joint dynamics and sensors)" if name == PLANT else f"joint DSP {n}")
        nodes.append(Node(name, comment=f"node id 0x{n:02x}: {what}"))
    order = {name: i for i, name in enumerate((CONTROLLER,) + JOINTS + (PLANT,))}
    nodes.sort(key=lambda node: order[node.name])
    can_messages = []
    for m in messages():
        signals = []
        for s in _signals(m):
            mux_ids = [int(s.mux[1:])] if s.mux.startswith("m") else None
            signals.append(CanSignal(
                s.name, s.start, s.length, "little_endian", s.signed,
                conversion=BaseConversion.factory(
                    scale=s.scale, offset=0,
                    choices=OrderedDict(s.choices) if s.choices else None),
                minimum=s.minimum, maximum=s.maximum, unit=s.unit, comment=s.comment,
                receivers=list(m.receivers), is_multiplexer=s.mux == "M",
                multiplexer_ids=mux_ids,
                multiplexer_signal="command" if mux_ids is not None else None))
        specifics = DbcSpecifics(attributes=OrderedDict(
            CANFD_BRS=DbcAttribute("1" if m.fd else "0", brs)))
        can_messages.append(CanMessage(
            m.frame_id, m.name, m.layout.length, signals, comment=m.comment,
            senders=[m.sender], cycle_time=m.cycle_ms or None, is_fd=m.fd,
            dbc_specifics=specifics, strict=True))
    return Database(can_messages, nodes, version=f"robot_bus {p.PROTOCOL_VERSION}",
                    dbc_specifics=DbcSpecifics(attributes=attributes,
                                               attribute_definitions=definitions))


DATABASE_COMMENT = (
    f"Robot bus of the robot-emu 7-axis flexible-joint robot, protocol {p.PROTOCOL_VERSION}. "
    "Generated by tools/make_dbc.py from robot_bus/frames.py: do not edit. SENSORS and "
    "MOTOR_TORQUE travel on the plant bus; every other frame on the robot bus. "
    "Little-endian; docs/protocol.md has every byte.")


def exact_decimal(text: str) -> str:
    """A number as cantools wrote it, written out exactly where it is a binary fraction
    of a raw count (a power-of-two scale, or such a scale times a raw limit): every
    binary float is a finite decimal, and Python's shortest repr only rounds back to
    the same double (5.960464477539063e-08 is not 2**-24 to a tool that reads
    decimals exactly; 5.9604644775390625e-08 is).  Decimal scales (0.01) stay as
    they are: their double is the approximation, not the meaning."""
    x = float(text)
    numerator, _ = x.as_integer_ratio()
    if Decimal(text) == Decimal(x) or abs(numerator).bit_length() > 32:
        return text
    sign, digits, exponent = Decimal(x).as_tuple()     # exact: no context rounding
    mantissa = "".join(map(str, digits)).rstrip("0")
    exponent += len(digits) - 1                          # of the first digit
    if -5 <= exponent < 16:
        whole, frac = (mantissa[:exponent + 1].ljust(exponent + 1, "0"),
                       mantissa[exponent + 1:]) if exponent >= 0 else \
            ("0", "0" * (-exponent - 1) + mantissa)
        return f"{'-' if sign else ''}{whole}.{frac}" if frac else f"{'-' if sign else ''}{whole}"
    return f"{'-' if sign else ''}{mantissa[0]}.{mantissa[1:] or '0'}e{exponent:+03d}"


_SIGNAL_NUMBERS = re.compile(r"^( SG_ .*?\()([^,]+),([^)]+)\) \[([^|]+)\|([^\]]+)\]", re.M)


def _exact_numbers(text: str) -> str:
    def exact(m):
        scale, offset, lo, hi = (exact_decimal(g) for g in m.groups()[1:])
        return f"{m.group(1)}{scale},{offset}) [{lo}|{hi}]"
    return _SIGNAL_NUMBERS.sub(exact, text)


def render_dbc() -> str:
    """The DBC text, as cantools writes it, with every signal's scale, offset and
    range written exactly (``exact_decimal``)."""
    text = _exact_numbers(build_database().as_dbc_string())
    # cantools keeps no database comment; the file's first CM_ says what it is
    head, sep, rest = text.partition("\nCM_ ")
    return f'{head}{sep[:-4]}CM_ "{DATABASE_COMMENT}";\nCM_ {rest}'


# --- document tables -----------------------------------------------------------------

def _type_name(f: Field) -> str:
    if f.code == "4s":
        return "4 bytes"
    return ("i" if f.signed else "u") + str(8 * f.size)


def _fmt_phys(x: float) -> str:
    return f"{x:.10g}"


def _scale_text(f: Field) -> str:
    if f.scale == p.POSITION_LSB_RAD:
        return "2^-24 rad (Q7.24)"
    if f.scale == p.PLANT_TORQUE_LSB_NM:
        return "2^-16 N m (Q15.16)"
    if f.scale == p.BUS_TORQUE_LSB_NM:
        return "0.01 N m"
    return "-"


def _range_text(f: Field) -> str:
    if f.reserved or f.code == "4s":
        return "-"
    if f.bits:
        return ", ".join(f"bit {b.bit}: {b.name}" for b in f.bits)
    if f.choices is not None:
        return f"{f.choices.__name__} (below)"
    lo, hi = f.value_limits()
    unit = f" {f.unit}" if f.unit else ""
    return f"{_fmt_phys(lo * f.scale)} .. {_fmt_phys(hi * f.scale)}{unit}"


def _md_table(header: tuple[str, ...], rows) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return out


FRAME_ORDER = ("SYNC", "COMMAND", "SENSORS", "MOTOR_TORQUE", "STATUS", "NMT", "HEARTBEAT",
               "EMCY", "SDO_REQUEST")


def _doc_layouts() -> list[str]:
    fd_of = {m.layout.kind: m.fd for m in messages()}
    out = []
    for kind in FRAME_ORDER:
        layout = LAYOUTS[kind]
        title = "SDO request and response" if kind == "SDO_REQUEST" else kind
        fmt = "CAN FD + BRS" if fd_of[kind] else "classic"
        size = f"{layout.length} byte{'s' if layout.length != 1 else ''}"
        out += ["", f"### {title} ({size}, {fmt})", ""]
        rows = []
        offset = 0
        for f in layout.fields:
            at, offset = offset, offset + f.size
            axis = re.fullmatch(r"(q2d|gravity)_(\d+)", f.name) if kind == "COMMAND" else None
            if axis:
                if axis.group(2) != "1":
                    continue
                at = f"{at} + 6 (a - 1)"
                name, doc = f"{axis.group(1)}_a", f.doc.replace("axis 1", "axis a")
            else:
                name, doc = ("(reserved)" if f.reserved else f.name), f.doc
            rows.append((at, f.size, _type_name(f), f"`{name}`", doc, _scale_text(f),
                         _range_text(f), f.notes or "-"))
        out += _md_table(("offset", "size", "type", "field", "meaning", "scale", "range",
                          "saturation / checks"), rows)
    return out


def _node_ranges(ids: list[int]) -> str:
    """0x01..0x07, 0x10, 0x20"""
    runs: list[list[int]] = []
    for i in sorted(ids):
        if runs and i == runs[-1][-1] + 1:
            runs[-1].append(i)
        else:
            runs.append([i])
    return ", ".join(f"0x{r[0]:02x}" if len(r) == 1 else f"0x{r[0]:02x}..0x{r[-1]:02x}"
                     for r in runs)


def _doc_cob_ids() -> list[str]:
    rows = []
    seen = set()
    for m in messages():
        kind = m.layout.kind
        if kind in seen:
            continue
        seen.add(kind)
        same = [x for x in messages() if x.layout.kind == kind]
        if len(same) == 1:
            cob, dbc = f"0x{m.frame_id:03x}", f"`{m.name}`"
        else:
            base = m.frame_id - m.node_id
            cob = f"0x{base:03x} + n (n = {_node_ranges([x.node_id for x in same])})"
            dbc = f"`{same[0].name}` .. `{same[-1].name}`"
        senders = {x.sender for x in same} - {NO_NODE}
        if len(senders) == 1:
            sender = senders.pop()
        elif senders <= set(JOINTS):
            sender = "joint n"
        else:
            sender = "node n"
        bus = "plant" if kind in ("SENSORS", "MOTOR_TORQUE") else "robot"
        rows.append((kind, cob, m.layout.length, "CAN FD + BRS" if m.fd else "classic",
                     bus, sender, dbc))
    return _md_table(("frame", "COB-ID", "length [B]", "format", "bus", "sender", "DBC messages"),
                     rows)


def _doc_enums() -> list[str]:
    out = []
    for enum in (p.JointState, p.CommandMode, p.NmtCommand, p.NmtState, p.SensorStatus,
                 p.MotorControl):
        doc = (enum.__doc__ or "").strip().splitlines()[0] if enum.__doc__ and \
            not enum.__doc__.startswith(("An enumeration", "Support for")) else ""
        kind = "bit" if issubclass(enum, IntFlag) else "value"
        out += ["", f"`{enum.__name__}`" + (f": {doc}" if doc else ""), ""]
        out += _md_table((kind, "name"), [(f"0x{int(e):02x}" if kind == "bit" else int(e),
                                           e.name) for e in enum])
    out += ["", "Kernel flags (`flags` of STATUS and MOTOR_TORQUE, c_kernels/joint_law.h):", ""]
    out += _md_table(("bit", "name", "meaning"),
                     [(f"0x{v:02x}", f"`{name}`", c) for v, name, c in KERNEL_FLAGS])
    return out


def _doc_emcy() -> list[str]:
    return _md_table(("code", "name"), [(f"0x{int(c):04x}", c.name) for c in p.EmcyCode])


def _doc_sdo() -> list[str]:
    kinds = {"f": "float32", "B": "u8", "H": "u16", "I": "u32", "i": "i32"}
    out = _md_table(("index", "sub", "name", "type", "unit", "access", "description"),
                    [(f"0x{o.index:04x}", o.subindex, f"`{o.name}`", kinds[o.kind], o.unit,
                      o.access, o.description) for o in p.JOINT_OBJECTS])
    out += ["", "Command specifiers (byte 0):", ""]
    out += _md_table(("specifier", "DBC label", "meaning"),
                     [(f"0x{v:02x}", name, doc) for v, name, doc in SDO_SPECIFIERS])
    out += ["", "Abort codes (data of an ABORT):", ""]
    out += _md_table(("code", "name"), [(f"0x{int(a):08x}", a.name) for a in p.SdoAbort])
    return out


def _doc_budgets() -> list[str]:
    out = []
    for title, budget in (
            ("Robot bus, default timing", bustime.robot_bus_budget(bustime.BusTiming())),
            ("Plant bus, default timing", bustime.plant_bus_budget(bustime.BusTiming())),
            ("Robot bus on classic CAN at 1 Mbit/s (hypothetical 8-byte split; refused)",
             bustime.robot_bus_budget(bustime.BusTiming.classic()))):
        out += ["", f"{title}:", "", "```", budget.format(), "```"]
    return out


def doc_sections() -> dict[str, list[str]]:
    return {"cob-ids": _doc_cob_ids(), "layouts": _doc_layouts(), "enums": _doc_enums(),
            "emcy": _doc_emcy(), "sdo": _doc_sdo(), "budgets": _doc_budgets()}


_SECTION = re.compile(r"(<!-- BEGIN generated: ([\w-]+) -->\n)(.*?)(<!-- END generated: \2 -->)",
                      re.S)


# generated sections of the same document that another tool writes
OTHER_GENERATORS = {"fault-table": "tools/fault_table.py"}


def render_doc(text: str) -> str:
    """``text`` with every generated section replaced by its current content."""
    sections = doc_sections()
    found = set()

    def replace(mo: re.Match) -> str:
        name = mo.group(2)
        if name in OTHER_GENERATORS:
            return mo.group(0)
        if name not in sections:
            raise SystemExit(f"make_dbc: {DOC_PATH.name} has an unknown generated section {name!r}")
        found.add(name)
        body = "\n".join(sections[name]).strip("\n")
        return f"{mo.group(1)}{body}\n{mo.group(4)}"

    out = _SECTION.sub(replace, text)
    missing = set(sections) - found
    if missing:
        raise SystemExit(f"make_dbc: {DOC_PATH.name} lacks the generated sections "
                         f"{sorted(missing)} (<!-- BEGIN generated: NAME --> ... "
                         f"<!-- END generated: NAME -->)")
    return out


# --- the C header -------------------------------------------------------------------
_C_UNITS = {"rad": "RAD", "N m": "NM", "rad/s": "RAD_PER_S"}


def _c_name(*parts: str) -> str:
    return "_".join(["FRAME", *parts]).upper()


def render_c_header() -> str:
    """frame_layout.h: each frame's payload length and its fields' byte offsets, and
    for each scaled field its counts per SI unit, its largest valid raw value and
    (measurements) its invalid marker; integer #defines only, so C99 code and
    cffi's cdef both read it."""
    lines = ["/*",
             " * frame_layout.h - the frame table of robot_bus/frames.py for C; generated",
             " * by tools/make_dbc.py, do not edit (tests check it is current).",
             " *",
             " * Payloads are little endian.  Per frame: _LENGTH in bytes; per field:",
             " * _OFFSET in bytes; per scaled field: _COUNTS_PER_<UNIT> (1 / its LSB),",
             " * _MAX (the largest valid raw value; -_MAX the smallest) and, for a",
             " * measurement, _INVALID (the raw value of an invalid reading).",
             " */",
             "#ifndef FRAME_LAYOUT_H", "#define FRAME_LAYOUT_H", ""]
    for layout in LAYOUTS.values():
        lines.append(f"/* {layout.kind}: {layout.length} bytes, {layout.bus} bus */")
        lines.append(f"#define {_c_name(layout.kind, 'LENGTH')} {layout.length}")
        offset = 0
        for f in layout.fields:
            lines.append(f"#define {_c_name(layout.kind, f.name, 'OFFSET')} {offset}")
            if f.role:
                per_unit = 1 / f.scale
                if per_unit != int(per_unit):
                    raise SystemExit(f"make_dbc: {layout.kind}.{f.name}: 1 / LSB = {per_unit} "
                                     f"is no integer; C cannot take it as a count")
                top = (1 << 8 * f.size - 1) - 1
                lines.append(f"#define {_c_name(layout.kind, f.name, 'COUNTS_PER', _C_UNITS[f.unit])}"
                             f" {int(per_unit)}")
                lines.append(f"#define {_c_name(layout.kind, f.name, 'MAX')} {top}")
                if f.invalid_raw is not None:
                    lines.append(f"#define {_c_name(layout.kind, f.name, 'INVALID')} "
                                 f"({-top} - 1)")
            offset += f.size
        lines.append("")
    lines.append("#endif /* FRAME_LAYOUT_H */")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a file is out of date")
    args = ap.parse_args(argv)
    targets = [(DBC_PATH, render_dbc()), (C_HEADER_PATH, render_c_header())]
    if DOC_PATH.exists():
        targets.append((DOC_PATH, render_doc(DOC_PATH.read_text())))
    stale = []
    for path, text in targets:
        old = path.read_bytes() if path.exists() else None
        if old == text.encode():
            continue
        stale.append(path)
        if not args.check:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(text.encode())
            print(f"wrote {path.relative_to(ROOT)}")
    if args.check and stale:
        print("out of date: " + ", ".join(str(s.relative_to(ROOT)) for s in stale)
              + " (run python tools/make_dbc.py)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
