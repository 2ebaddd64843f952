"""Every field of a frame, raw and in units, and how two frames differ field by field."""
from __future__ import annotations

from dataclasses import dataclass

from robot_bus import protocol as p
from robot_bus.capture import CapturedFrame

@dataclass(frozen=True)
class FieldDifference:
    field: str
    recorded_raw: object
    recorded: str
    live_raw: object
    live: str

    def text(self) -> str:
        return (f"field {self.field}: recorded raw {self.recorded_raw} ({self.recorded}), "
                f"live raw {self.live_raw} ({self.live})")


def _table_fields(layout, v, data: bytes) -> dict[str, tuple[object, str]]:
    """The fields of a frame whose codec is compiled from the table, by its row."""
    out: dict[str, tuple[object, str]] = {}
    offset = 0
    for f in layout.fields:
        if f.reserved:
            raw = int.from_bytes(data[offset:offset + f.size], "little")
            out[f.name] = (raw, f"0x{raw:02x}")
        elif f.role:
            name = p.si_name(f)
            out[name] = (getattr(v, p.member_name(f)), f"{getattr(v, name):.9g} {f.unit}")
        elif f.choices is not None:
            value = getattr(v, f.name)
            out[f.name] = (int(value), value.name)
        elif f.bits:
            raw = int(getattr(v, f.name))
            names = ", ".join(b.name.replace("_", " ") for b in f.bits if raw >> b.bit & 1)
            out[f.name] = (raw, f"0x{raw:02x}" + (f" {names}" if names else ""))
        elif f.name == "cycle16":
            out[f.name] = (v.cycle16, str(v.cycle16))
        else:
            raw = getattr(v, f.name)
            out[f.name] = (raw, f"0x{raw:02x}")
        offset += f.size
    return out


def frame_fields(arbitration_id: int, data: bytes) -> dict[str, tuple[object, str]]:
    """Every field of a frame: name -> (raw wire value, value in units).

    Raises ``ProtocolError`` for a frame the codec refuses.
    """
    kind, v = p.decode(arbitration_id, data)
    n = kind.name
    if n in p.COMPILED_FRAMES:
        return _table_fields(p.LAYOUTS[n], v, data)
    if n in ("SDO_RESPONSE", "SDO_REQUEST"):
        out = {"command": (v.command, f"0x{v.command:02x}"),
               "index": (v.index, f"0x{v.index:04x}"), "subindex": (v.subindex, str(v.subindex))}
        raw = int.from_bytes(v.data, "little")
        obj = p.JOINT_OBJECT_BY_KEY.get((v.index, v.subindex))
        if v.is_abort:
            out["data"] = (f"0x{raw:08x}", p.abort_name(v.abort_code))
        elif obj is not None and v.size is not None:
            out["data"] = (f"0x{raw:08x}", f"{obj.name} = {p.unpack_value(obj, v.data)!r} {obj.unit}")
        else:
            out["data"] = (f"0x{raw:08x}", v.data.hex())
        return out
    if n == "EMCY":
        return {"code": (int(v.code), f"0x{int(v.code):04x} {v.code.name}"),
                "error_register": (v.error_register, f"0x{v.error_register:02x}"),
                "node_state": (v.node_state, str(v.node_state)),
                "cycle16": (v.cycle16, str(v.cycle16)), "detail": (v.detail, str(v.detail))}
    if n == "HEARTBEAT":
        return {"state": (int(v), v.name)}
    if n == "SYNC":
        return {"cycle": (v, str(v))}
    if n == "NMT":
        command, node = v
        return {"command": (int(command), command.name), "node": (node, str(node))}
    if n == "COMMAND":
        out = {"cycle16": (v.cycle16, str(v.cycle16)), "mode": (int(v.mode), v.mode.name),
               "enable_mask": (v.enable_mask, f"0x{v.enable_mask:02x}")}
        for a in range(p.N_AXES):
            out[f"q2d_rad[{a + 1}]"] = (v.q2d_raw[a], f"{v.q2d_rad[a]:.9g} rad")
            out[f"gravity_nm[{a + 1}]"] = (v.gravity_raw[a], f"{v.gravity_nm[a]:.9g} N m")
            out[f"q2d_dot_rad_per_s[{a + 1}]"] = (v.q2d_dot_raw[a],
                                                   f"{v.q2d_dot_rad_per_s[a]:.9g} rad/s")
        return out
    raise AssertionError(n)   # every kind of protocol.classify is listed above


def frame_quantities(arbitration_id: int, data: bytes) -> dict[str, tuple[float, str]]:
    """The fields of a frame that are physical quantities: name -> (value, unit)."""
    kind, v = p.decode(arbitration_id, data)
    n = kind.name
    if n in p.COMPILED_FRAMES:
        return {p.si_name(f): (getattr(v, p.si_name(f)), f.unit)
                for f in p.LAYOUTS[n].fields if f.role}
    if n == "COMMAND":
        out = {}
        for a in range(p.N_AXES):
            out[f"q2d_rad[{a + 1}]"] = (v.q2d_rad[a], "rad")
            out[f"gravity_nm[{a + 1}]"] = (v.gravity_nm[a], "N m")
            out[f"q2d_dot_rad_per_s[{a + 1}]"] = (v.q2d_dot_rad_per_s[a], "rad/s")
        return out
    return {}


def frame_decodes(frame: CapturedFrame) -> bool:
    try:
        p.decode(frame.arbitration_id, frame.data)
    except p.ProtocolError:
        return False
    return True


def field_differences(recorded: CapturedFrame, live: CapturedFrame,
                      tolerance: dict[str, float] | None = None,
                      tolerated: dict | None = None) -> list[FieldDifference]:
    """What differs between two frames of one COB-ID, field by field ([] if identical).

    ``tolerance``: unit -> largest difference accepted ({"N m": 0.05, "rad": 1e-5}); a
    quantity within it is no difference, and goes to ``tolerated`` (field -> [frames,
    largest |difference|, unit])."""
    out = []
    if recorded.is_fd != live.is_fd:
        fmt = {True: "CAN FD", False: "classic CAN"}
        out.append(FieldDifference("frame format", int(recorded.is_fd), fmt[recorded.is_fd],
                                   int(live.is_fd), fmt[live.is_fd]))
    if recorded.data == live.data:
        return out
    try:
        a = frame_fields(recorded.arbitration_id, recorded.data)
        b = frame_fields(live.arbitration_id, live.data)
    except p.ProtocolError as exc:
        return out + [FieldDifference("data bytes", recorded.data.hex(), f"{len(recorded.data)} B",
                                      live.data.hex(), f"{len(live.data)} B; {exc}")]
    quantities = None
    within = 0
    for name, (raw_a, text_a) in a.items():
        raw_b, text_b = b[name]
        if raw_a == raw_b:
            continue
        if tolerance:
            if quantities is None:
                qa = frame_quantities(recorded.arbitration_id, recorded.data)
                qb = frame_quantities(live.arbitration_id, live.data)
                quantities = {k: (qa[k][0], qb[k][0], qa[k][1]) for k in qa}
            q = quantities.get(name)
            if q is not None and q[2] in tolerance and abs(q[0] - q[1]) <= tolerance[q[2]]:
                within += 1
                if tolerated is not None:
                    entry = tolerated.setdefault(name, [0, 0.0, q[2]])
                    entry[0] += 1
                    entry[1] = max(entry[1], abs(q[0] - q[1]))
                continue
        out.append(FieldDifference(name, raw_a, text_a, raw_b, text_b))
    if (len(out) == 0 and not within) or (out and all(d.field == "frame format" for d in out)):
        # equal fields, unequal bytes: bits the decoder does not look at
        out.append(FieldDifference("data bytes", recorded.data.hex(), "undecoded bits",
                                   live.data.hex(), "undecoded bits"))
    return out
