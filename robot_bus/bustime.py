"""Bus-time model: worst-case time on the wire of every frame of a cycle.

vcan has no bit timing, so the emulator accounts for bus time itself and
refuses a configuration whose cycle cannot fit its period.

Frame length
------------
The bit counts are those of the Linux kernel's ``can_frame_bits(is_fd, is_eff,
bitstuffing=true, intermission=true, data_len)`` (include/linux/can/length.h,
2023 version by Vincent Mailhol): worst-case dynamic bit stuffing (one stuff bit
every four bits after the first, ``n + (n - 1) // 4`` over SOF .. end of data
for CAN FD, SOF .. CRC for classic CAN), CAN FD's fixed stuff bits and stuff
count in the CRC field, ACK, EOF and the 3-bit intermission (so back-to-back
frames are counted SOF to SOF).  A classic 8-byte standard frame is 135 bits.

Two phases of a CAN FD frame with BRS
-------------------------------------
With bit-rate switch the bit rate changes at the sample point of the BRS bit
and changes back at the sample point of the CRC delimiter.  This model
assigns whole bits (``frame_bits`` returns ``(nominal_bits, data_bits)``):

- nominal (arbitration) phase: SOF, identifier (11 bits; 29 + SRR + IDE for
  extended frames), RRS, IDE, FDF, res, **BRS** - 17 bits for a standard
  frame, 36 for an extended one - plus the dynamic stuff bits that the
  kernel's formula gives those bits on their own (``n + (n - 1) // 4``), then
  the **CRC delimiter**, ACK slot, ACK delimiter, EOF (7) and intermission (3).
- data phase: ESI, DLC (4), the data bytes, the remaining dynamic stuff bits
  (the kernel's stuffed count of header + data minus the nominal share) and
  the CRC field without its delimiter (stuff count 4, CRC17 or CRC21, fixed
  stuff bits 6 or 7).

BRS and the CRC delimiter count as nominal bits because most of each bit's
time is at the nominal rate (the switch happens at their sample points); this
errs towards a longer frame.  ``nominal + data`` is always exactly the
kernel's ``can_frame_bits(true, is_eff, true, true, len)``.  Classic frames,
and CAN FD frames without BRS, run every bit at the nominal rate:
``frame_bits`` returns ``(all bits, 0)`` for them.

Units: bits, bit/s, seconds (``*_s``); the formatted tables show µs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from robot_bus import protocol
from robot_bus.frames import CYCLE_PERIOD_S
from robot_bus.protocol import RobotBusError

__all__ = [
    "BusBudgetError", "BusTiming", "BudgetRow", "CycleBudget", "CLASSIC_DATA_LENGTHS",
    "FD_DATA_LENGTHS", "frame_bits", "frame_time_s", "cycle_budget", "robot_bus_budget",
    "plant_bus_budget", "check_budget",
]


class BusBudgetError(RobotBusError):
    """A bus configuration that is invalid or whose cycle does not fit its period."""


CLASSIC_DATA_LENGTHS = tuple(range(9))
FD_DATA_LENGTHS = tuple(range(9)) + (12, 16, 20, 24, 32, 48, 64)
_FD_LENGTHS_TEXT = "0..8, 12, 16, 20, 24, 32, 48, 64"

# include/linux/can/length.h (bits, before dynamic stuffing)
_CAN_HEADER_SFF_BITS = 19          # SOF, ID 11, RTR, IDE, FDF(r0), DLC 4
_CAN_HEADER_EFF_BITS = 39
_CANFD_HEADER_SFF_BITS = 22        # SOF, ID 11, RRS, IDE, FDF, res, BRS, ESI, DLC 4
_CANFD_HEADER_EFF_BITS = 41
_CAN_CRC_FIELD_BITS = 16           # CRC15 + delimiter
_CANFD_CRC17_FIELD_BITS = 28       # stuff count 4, CRC17, delimiter, 6 fixed stuff bits
_CANFD_CRC21_FIELD_BITS = 33       # stuff count 4, CRC21, delimiter, 7 fixed stuff bits
_CAN_FOOTER_BITS = 9               # ACK slot, ACK delimiter, EOF 7
_CAN_INTERMISSION_BITS = 3

# this model's split of the CAN FD header: the part sent at the nominal rate
_CANFD_ARBITRATION_SFF_BITS = 17   # SOF, ID 11, RRS, IDE, FDF, res, BRS
_CANFD_ARBITRATION_EFF_BITS = 36   # SOF, ID 11, SRR, IDE, ID ext 18, RRS, FDF, res, BRS
_CRC_DELIMITER_BITS = 1


def _stuffed(n_bits: int) -> int:
    """Worst-case length after dynamic bit stuffing (the kernel's can_bitstuffing_len)."""
    return n_bits + (n_bits - 1) // 4


def _check_data_len(data_len, fd: bool) -> None:
    accepted = FD_DATA_LENGTHS if fd else CLASSIC_DATA_LENGTHS
    if isinstance(data_len, bool) or not isinstance(data_len, int) or data_len not in accepted:
        kind, text = ("a CAN FD", _FD_LENGTHS_TEXT) if fd else ("a classic CAN", "0..8")
        raise BusBudgetError(f"data_len={data_len!r} is not {kind} data length "
                             f"(accepted: {text} bytes)")


def frame_bits(data_len: int, *, fd: bool, extended: bool = False,
               brs: bool | None = None) -> tuple[int, int]:
    """Worst-case bits of one frame on the wire: ``(nominal_bits, data_bits)``.

    ``data_len`` in bytes (classic 0..8, CAN FD 0..8, 12, 16, 20, 24, 32, 48, 64).
    ``brs`` (CAN FD only; default: on for FD frames) splits the bits into the
    nominal and the data phase as the module docstring says; classic frames and
    FD frames with ``brs=False`` return ``(all bits, 0)``.  Intermission included.
    """
    _check_data_len(data_len, fd)
    if brs is None:
        brs = fd
    if brs and not fd:
        raise BusBudgetError("brs=True needs fd=True: a classic CAN frame has no bit-rate "
                             "switch (accepted: brs=False or None with fd=False)")
    tail = _CAN_FOOTER_BITS + _CAN_INTERMISSION_BITS
    if not fd:
        header = _CAN_HEADER_EFF_BITS if extended else _CAN_HEADER_SFF_BITS
        return _stuffed(header + 8 * data_len + _CAN_CRC_FIELD_BITS) + tail, 0
    header = _CANFD_HEADER_EFF_BITS if extended else _CANFD_HEADER_SFF_BITS
    crc = _CANFD_CRC17_FIELD_BITS if data_len <= 16 else _CANFD_CRC21_FIELD_BITS
    stuffed = _stuffed(header + 8 * data_len)
    if not brs:
        return stuffed + crc + tail, 0
    arbitration = _stuffed(_CANFD_ARBITRATION_EFF_BITS if extended
                           else _CANFD_ARBITRATION_SFF_BITS)
    nominal = arbitration + _CRC_DELIMITER_BITS + tail
    data = stuffed - arbitration + crc - _CRC_DELIMITER_BITS
    return nominal, data


def _fmt_rate(bps: int) -> str:
    for div, unit in ((1_000_000, "Mbit/s"), (1_000, "kbit/s")):
        if bps >= div:
            return f"{bps / div:g} {unit}"
    return f"{bps} bit/s"


@dataclass(frozen=True)
class BusTiming:
    """Bit timing of one bus.

    ``nominal_bitrate_bps``: arbitration (and classic) bit rate;
    ``data_bitrate_bps``: CAN FD data-phase bit rate, used only with ``brs``;
    ``fd``: CAN FD bus; ``brs``: FD frames switch to the data bit rate.
    A classic bus is ``BusTiming(fd=False, brs=False)`` or ``BusTiming.classic()``.
    """

    nominal_bitrate_bps: int = 1_000_000
    data_bitrate_bps: int = 5_000_000
    fd: bool = True
    brs: bool = True

    def __post_init__(self) -> None:
        for name in ("nominal_bitrate_bps", "data_bitrate_bps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise BusBudgetError(f"BusTiming.{name} = {value!r}: accepted values are "
                                     f"positive integers (bit/s)")
        if self.data_bitrate_bps < self.nominal_bitrate_bps:
            raise BusBudgetError(
                f"BusTiming.data_bitrate_bps = {self.data_bitrate_bps} is below "
                f"nominal_bitrate_bps = {self.nominal_bitrate_bps}: accepted values are "
                f">= {self.nominal_bitrate_bps} bit/s")
        for name in ("fd", "brs"):
            if not isinstance(getattr(self, name), bool):
                raise BusBudgetError(f"BusTiming.{name} = {getattr(self, name)!r}: accepted "
                                     f"values are True or False")
        if self.brs and not self.fd:
            raise BusBudgetError("BusTiming.brs = True needs fd = True (a classic CAN bus has "
                                 "no bit-rate switch): accepted values with fd=False: "
                                 "brs=False, e.g. BusTiming.classic()")

    @classmethod
    def classic(cls, bitrate_bps: int = 1_000_000) -> "BusTiming":
        """A classic CAN bus at ``bitrate_bps``."""
        return cls(nominal_bitrate_bps=bitrate_bps, data_bitrate_bps=bitrate_bps,
                   fd=False, brs=False)

    def describe(self) -> str:
        if not self.fd:
            return f"classic CAN at {_fmt_rate(self.nominal_bitrate_bps)}"
        if not self.brs:
            return f"CAN FD without BRS at {_fmt_rate(self.nominal_bitrate_bps)}"
        return (f"CAN FD at {_fmt_rate(self.nominal_bitrate_bps)} arbitration / "
                f"{_fmt_rate(self.data_bitrate_bps)} data (BRS)")


def _frame_split(data_len: int, timing: BusTiming, fd: bool | None,
                 extended: bool) -> tuple[bool, int, int]:
    if fd is None:
        fd = timing.fd
    if fd and not timing.fd:
        raise BusBudgetError(f"a CAN FD frame cannot be sent on {timing.describe()} "
                             f"(accepted: fd=False or None on a classic bus)")
    nominal, data = frame_bits(data_len, fd=fd, extended=extended, brs=fd and timing.brs)
    return fd, nominal, data


def _bits_time_s(nominal: int, data: int, timing: BusTiming) -> float:
    return nominal / timing.nominal_bitrate_bps + data / timing.data_bitrate_bps


def frame_time_s(data_len: int, timing: BusTiming, *, fd: bool | None = None,
                 extended: bool = False) -> float:
    """Worst-case time of one frame on the bus, SOF to the next SOF, in seconds.

    ``fd`` None: the bus's format (``timing.fd``).  A classic frame on an FD bus
    runs at the nominal rate; an FD frame uses the data rate if ``timing.brs``.
    """
    _, nominal, data = _frame_split(data_len, timing, fd, extended)
    return _bits_time_s(nominal, data, timing)


@dataclass(frozen=True)
class BudgetRow:
    """One kind of frame in a cycle: ``count`` frames of ``data_bytes`` each."""

    name: str
    count: int
    data_bytes: int
    fd: bool
    nominal_bits: int       # per frame
    data_bits: int          # per frame (0 without BRS)
    time_per_frame_s: float
    total_s: float


@dataclass
class CycleBudget:
    """Bus time of one cycle.  ``load_fraction`` = ``bus_time_s / period_s``."""

    bus: str
    timing: BusTiming
    period_s: float
    rows: tuple[BudgetRow, ...]
    bus_time_s: float
    load_fraction: float
    # the (name, length, fd, count) entries the rows were built from
    frames: tuple[tuple[str, int, bool, int], ...] = field(repr=False, default=())

    def fits(self, max_load_fraction: float = 1.0) -> bool:
        return self.load_fraction <= max_load_fraction

    def format(self) -> str:
        """The budget as a plain-text table (times in µs)."""
        head = (f"{self.bus}: {self.timing.describe()}, worst-case bit stuffing, "
                f"cycle {self.period_s * 1e6:.1f} µs")
        cols = (f"{'frame':<24} {'count':>5} {'data [B]':>8} {'bits/frame [nom+data]':>21} "
                f"{'per frame [µs]':>14} {'total [µs]':>10}")
        lines = [head, cols, "-" * len(cols)]
        for r in self.rows:
            bits = f"{r.nominal_bits} + {r.data_bits}"
            lines.append(f"{r.name:<24} {r.count:>5} {r.data_bytes:>8} {bits:>21} "
                         f"{r.time_per_frame_s * 1e6:>14.1f} {r.total_s * 1e6:>10.1f}")
        lines.append("-" * len(cols))
        lines.append(f"{'bus time per cycle':<24} {sum(r.count for r in self.rows):>5} "
                     f"{'':>8} {'':>21} {'':>14} {self.bus_time_s * 1e6:>10.1f}")
        lines.append(f"load: {100 * self.load_fraction:.1f} % of the "
                     f"{self.period_s * 1e6:.1f} µs cycle")
        return "\n".join(lines)


def _check_period(period_s) -> float:
    try:
        p = float(period_s)
    except (TypeError, ValueError):
        p = math.nan
    if not (math.isfinite(p) and p > 0):
        raise BusBudgetError(f"period_s = {period_s!r}: accepted values are finite "
                             f"positive seconds (e.g. 1e-3)")
    return p


def cycle_budget(frames, timing: BusTiming, period_s: float = CYCLE_PERIOD_S,
                 bus: str = "bus") -> CycleBudget:
    """Budget of ``frames``: (name, data length, fd, count) per kind, as in
    ``protocol.ROBOT_BUS_CYCLE``.

    On a classic bus (``timing.fd`` False) an FD frame of at most 8 bytes is
    sent as a classic frame of the same length, and a longer one counts as
    ``ceil(len / 8)`` classic 8-byte frames.  That is a hypothetical classic
    layout (the protocol has none), for comparing classic CAN with CAN FD.
    """
    period = _check_period(period_s)
    if not isinstance(timing, BusTiming):
        raise BusBudgetError(f"timing = {timing!r}: accepted values are BusTiming instances")
    rows = []
    for name, length, fd, count in frames:
        if fd and not timing.fd and length > 8:
            parts = math.ceil(length / 8)
            name, length, count = f"{name} as {parts} x 8 B", 8, count * parts
        fd_on_wire, nominal, data = _frame_split(length, timing, fd and timing.fd, False)
        t = _bits_time_s(nominal, data, timing)
        rows.append(BudgetRow(name, count, length, fd_on_wire, nominal, data, t, count * t))
    bus_time = sum(r.total_s for r in rows)
    return CycleBudget(bus, timing, period, tuple(rows), bus_time, bus_time / period,
                       tuple(frames))


_PER_AXIS = frozenset({"STATUS", "SENSORS", "MOTOR_TORQUE"})


def _per_axis(cycle, n_axes) -> tuple:
    if isinstance(n_axes, bool) or not isinstance(n_axes, int) or not 1 <= n_axes <= protocol.N_AXES:
        raise BusBudgetError(f"n_axes = {n_axes!r}: accepted values are 1..{protocol.N_AXES} "
                             f"(COMMAND carries {protocol.N_AXES} axes)")
    return tuple((name, length, fd, n_axes if name in _PER_AXIS else count)
                 for name, length, fd, count in cycle)


def robot_bus_budget(timing: BusTiming = BusTiming(), period_s: float = CYCLE_PERIOD_S,
                     n_axes: int = protocol.N_AXES) -> CycleBudget:
    """Robot bus per cycle: SYNC, COMMAND and ``n_axes`` STATUS frames
    (``protocol.ROBOT_BUS_CYCLE``).  On classic CAN the frames longer than 8
    bytes count as ceil(len / 8) classic 8-byte frames: a hypothetical classic
    layout, since the protocol's cyclic frames are CAN FD."""
    return cycle_budget(_per_axis(protocol.ROBOT_BUS_CYCLE, n_axes), timing, period_s,
                        bus="robot bus")


def plant_bus_budget(timing: BusTiming = BusTiming(), period_s: float = CYCLE_PERIOD_S,
                     n_axes: int = protocol.N_AXES) -> CycleBudget:
    """Plant bus per cycle: ``n_axes`` SENSORS and MOTOR_TORQUE frames
    (``protocol.PLANT_BUS_CYCLE``); classic CAN as in ``robot_bus_budget``."""
    return cycle_budget(_per_axis(protocol.PLANT_BUS_CYCLE, n_axes), timing, period_s,
                        bus="plant bus")


def _fd_alternative(timing: BusTiming) -> BusTiming:
    data = timing.data_bitrate_bps
    if data <= timing.nominal_bitrate_bps:
        data = max(BusTiming.data_bitrate_bps, timing.nominal_bitrate_bps)
    return BusTiming(timing.nominal_bitrate_bps, data, fd=True, brs=True)


def check_budget(budget: CycleBudget, max_load_fraction: float = 1.0) -> CycleBudget:
    """``budget`` if its load is at most ``max_load_fraction``, else ``BusBudgetError``
    saying how much bus time the cycle needs, at which bit rates, and what would fit."""
    if not (isinstance(max_load_fraction, (int, float)) and 0 < max_load_fraction <= 1):
        raise BusBudgetError(f"max_load_fraction = {max_load_fraction!r}: accepted values "
                             f"are 0 < fraction <= 1")
    if budget.fits(max_load_fraction):
        return budget
    t = budget.timing
    allowed_s = max_load_fraction * budget.period_s
    options = []
    if budget.frames and not (t.fd and t.brs):
        alt = cycle_budget(budget.frames, _fd_alternative(t), budget.period_s, budget.bus)
        verdict = "fits" if alt.fits(max_load_fraction) else "does not fit either"
        options.append(f"use {alt.timing.describe()}: {alt.bus_time_s * 1e6:.1f} µs "
                       f"({100 * alt.load_fraction:.1f} %), {verdict}")
    if t.fd and t.brs:
        nominal_s = sum(r.count * r.nominal_bits for r in budget.rows) / t.nominal_bitrate_bps
        data_bits = sum(r.count * r.data_bits for r in budget.rows)
        if data_bits and nominal_s < allowed_s:
            need = math.ceil(data_bits / (allowed_s - nominal_s) / 10_000) * 10_000
            options.append(f"a data bit rate of at least {_fmt_rate(need)}")
    options.append(f"a period of at least {budget.bus_time_s / max_load_fraction * 1e6:.1f} µs")
    raise BusBudgetError(
        f"{budget.bus}: the {budget.period_s * 1e6:.1f} µs cycle needs "
        f"{budget.bus_time_s * 1e6:.1f} µs of bus time "
        f"({100 * budget.load_fraction:.1f} % of the period, limit "
        f"{100 * max_load_fraction:.1f} %) on {t.describe()} with worst-case bit stuffing; "
        f"what would fit: " + "; or ".join(options))
