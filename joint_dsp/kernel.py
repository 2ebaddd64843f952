"""Thin Python layer over the C joint law (``c_kernels/joint_law.c``, eq. 6).

The law itself lives only in C.  This module validates parameters, converts
them to the kernel's representation (SI doubles for the ``"float"`` variant,
Q formats for the ``"fixed"`` one, see ``Q_FORMATS``), quantizes sensor inputs
for the fixed variant, and turns results back into SI values.

- ``JointLaw``: one joint (one kernel instance), scalar API; what a joint DSP
  node runs.
- ``JointLawBank``: n joints in one C call over arrays of structs, with numpy
  views on the cffi buffers; what the single-process loop runs.

Parameters that are not finite, out of physical range or not representable in
their Q format raise ``ParameterError`` naming the field, the value and the
accepted range.  Non-finite sensor inputs are not raised: the kernel reports
them (``FLAG_INVALID_INPUT``, tau_m = 0) so a node can go to its safe state
instead of dying mid-cycle; in the fixed variant they become ``JLQ_INVALID``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np

from c_kernels._joint_law import ffi, lib
from joint_dsp.errors import ParameterError
from joint_dsp.gains import DEFAULT_DERIVATIVE_FILTER_S, DEFAULT_PERIOD_S, JointGains
from robot_bus.frames import MOTOR_TORQUE_LENGTH, STATUS_LENGTH

VARIANTS = ("float", "fixed")

FLAG_SATURATED = lib.JL_FLAG_SATURATED
FLAG_INVALID_INPUT = lib.JL_FLAG_INVALID_INPUT
FLAG_NOT_PRIMED = lib.JL_FLAG_NOT_PRIMED
FLAG_INTERNAL_SAT = lib.JL_FLAG_INTERNAL_SAT
FLAG_INPUT_CLIPPED = lib.JL_FLAG_INPUT_CLIPPED
JLQ_INVALID = lib.JLQ_INVALID
WIRE_REFUSED_Q1 = lib.JLW_REFUSED_Q1     # step_wire: readings the joint refused
WIRE_REFUSED_Q2 = lib.JLW_REFUSED_Q2
WIRE_REFUSED_TAU = lib.JLW_REFUSED_TAU
INT32_MAX = 2**31 - 1
# gains changed while running fade in over this (bumpless transfer): a few cycles
# smooth the torque step a switch would give, well inside the loops' 25-50 ms
DEFAULT_GAIN_SWITCH_TIME_CONSTANT_S = 0.02

# Fractional bits of every fixed-point field (joint_law.h documents the formats).
Q_FORMATS: dict[str, int] = {
    # signals
    "q1": 24, "q2": 24, "q2d": 24, "q1d": 24, "q2_error": 24, "q1_prev": 24,
    "tau": 16, "g": 16, "tau_m": 16, "tau_prev": 16,
    "q1_dot": 20, "tau_dot": 12, "q2d_dot": 20,
    # parameters
    "kp": 8, "kd": 8, "kt_over_k": 23, "ks_over_k": 32, "compliance": 39,
    "tau_max": 16, "friction_coulomb": 16, "friction_mu": 30,
    "friction_viscous": 8, "friction_inv_band": 16,
    "filter_a": 30, "filter_b": 16, "switch_decay": 30,
    # state of a gain switch (bumpless transfer)
    "e_q1_last": 24, "q2d_dot_last": 20, "g_last": 16, "switch_offset": 16,
}
INPUT_FIELDS = ("q1", "q2", "tau", "q2d", "g", "q2d_dot")
OUTPUT_FIELDS = ("tau_m", "q1d", "q1_dot", "tau_dot", "q2_error")
# What the user set, for the kernel fields derived from LawConfig (error messages).
DERIVED_FROM = {
    "kt_over_k": "kt_nm_per_rad / stiffness_nm_per_rad",
    "ks_over_k": "ks_nms_per_rad / stiffness_nm_per_rad",
    "compliance": "1 / stiffness_nm_per_rad",
    "friction_inv_band": "1 / velocity_band_rad_per_s",
    "filter_a": "derivative_filter_s / (derivative_filter_s + period_s)",
    "filter_b": "1 / (derivative_filter_s + period_s)",
    "switch_decay": "exp(-period_s / gain_switch_time_constant_s)",
}
_SCALE = {name: 2.0 ** frac for name, frac in Q_FORMATS.items()}   # SI -> raw
_LSB = {name: 2.0 ** -frac for name, frac in Q_FORMATS.items()}    # raw -> SI
# A parameter may lose at most this fraction to rounding into its Q format.
MAX_PARAM_QUANTIZATION_ERROR = 1e-3


def q_name(field_name: str) -> str:
    """The Qm.n name of a field's format, e.g. 'Q7.24' (m may be negative)."""
    frac = Q_FORMATS[field_name]
    return f"Q{31 - frac}.{frac}"


def lsb(field_name: str) -> float:
    """Value of one LSB of a fixed-point field, in its SI unit."""
    return _LSB[field_name]


@dataclass(frozen=True)
class FrictionCompensation:
    """Model-based compensation of eq. (4); all zero (the default) is off.

    sign(q1_dot) is replaced by a ramp of width ``velocity_band_rad_per_s``
    so the compensation does not chatter at rest.
    """

    coulomb_nm: float = 0.0
    torque_dependent: float = 0.0
    viscous_nms_per_rad: float = 0.0
    velocity_band_rad_per_s: float = 1e-3


@dataclass(frozen=True)
class LawConfig:
    """Everything one joint's law needs, in SI units."""

    gains: JointGains
    stiffness_nm_per_rad: float
    motor_torque_limit_nm: float
    friction_compensation: FrictionCompensation = field(default_factory=FrictionCompensation)
    derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S
    period_s: float = DEFAULT_PERIOD_S
    # a change of gains while running fades in over this time constant (bumpless
    # transfer, jl*_switch_gains); 0: the new gains act at once
    gain_switch_time_constant_s: float = DEFAULT_GAIN_SWITCH_TIME_CONSTANT_S

    def kernel_values(self) -> dict[str, float]:
        """The kernel's parameter fields in SI units (validated)."""
        g = self.gains
        fc = self.friction_compensation
        _require_finite(self, "kp_nm_per_rad", g.kp_nm_per_rad)
        _require_finite(self, "kd_nms_per_rad", g.kd_nms_per_rad)
        _require_finite(self, "kt_nm_per_rad", g.kt_nm_per_rad)
        _require_finite(self, "ks_nms_per_rad", g.ks_nms_per_rad)
        _require_positive(self, "stiffness_nm_per_rad", self.stiffness_nm_per_rad)
        _require_positive(self, "motor_torque_limit_nm", self.motor_torque_limit_nm)
        _require_positive(self, "period_s", self.period_s)
        _require_nonnegative(self, "derivative_filter_s", self.derivative_filter_s)
        _require_nonnegative(self, "gain_switch_time_constant_s", self.gain_switch_time_constant_s)
        _require_nonnegative(self, "friction_compensation.coulomb_nm", fc.coulomb_nm)
        _require_nonnegative(self, "friction_compensation.torque_dependent", fc.torque_dependent)
        _require_nonnegative(self, "friction_compensation.viscous_nms_per_rad", fc.viscous_nms_per_rad)
        _require_positive(self, "friction_compensation.velocity_band_rad_per_s", fc.velocity_band_rad_per_s)
        k = self.stiffness_nm_per_rad
        denominator_s = self.derivative_filter_s + self.period_s
        return {
            "kp": g.kp_nm_per_rad,
            "kd": g.kd_nms_per_rad,
            "kt_over_k": g.kt_nm_per_rad / k,
            "ks_over_k": g.ks_nms_per_rad / k,
            "compliance": 1.0 / k,
            "tau_max": self.motor_torque_limit_nm,
            "friction_coulomb": fc.coulomb_nm,
            "friction_mu": fc.torque_dependent,
            "friction_viscous": fc.viscous_nms_per_rad,
            "friction_inv_band": 1.0 / fc.velocity_band_rad_per_s,
            "filter_a": self.derivative_filter_s / denominator_s,
            "filter_b": 1.0 / denominator_s,
            "switch_decay": (math.exp(-self.period_s / self.gain_switch_time_constant_s)
                             if self.gain_switch_time_constant_s > 0 else 0.0),
        }


def _require_finite(owner, name: str, value: float) -> None:
    if not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(value):
        raise ParameterError(f"{type(owner).__name__}.{name} = {value!r}: must be a finite number")


def _require_positive(owner, name: str, value: float) -> None:
    _require_finite(owner, name, value)
    if value <= 0:
        raise ParameterError(f"{type(owner).__name__}.{name} = {value!r}: must be > 0")


def _require_nonnegative(owner, name: str, value: float) -> None:
    _require_finite(owner, name, value)
    if value < 0:
        raise ParameterError(f"{type(owner).__name__}.{name} = {value!r}: must be >= 0")


def to_fixed_param(name: str, value: float) -> int:
    """SI value -> Q-format integer of parameter ``name``; refuses what does not fit.

    Raises ParameterError when the value is outside the format's range or
    when rounding would change a non-zero value by more than
    MAX_PARAM_QUANTIZATION_ERROR (relative).
    """
    frac = Q_FORMATS[name]
    raw = round(value * 2.0**frac)
    label = f"{name} = {DERIVED_FROM[name]}" if name in DERIVED_FROM else name
    if abs(raw) > INT32_MAX:
        raise ParameterError(
            f"{label} = {value:.6g} does not fit the fixed-point format {q_name(name)}: "
            f"|{name}| must be < {INT32_MAX * 2.0**-frac:.6g}")
    if value != 0.0 and abs(raw * 2.0**-frac - value) > MAX_PARAM_QUANTIZATION_ERROR * abs(value):
        raise ParameterError(
            f"{label} = {value:.6g} is too small for the fixed-point format {q_name(name)} "
            f"(LSB {2.0**-frac:.3g}): it would lose more than {MAX_PARAM_QUANTIZATION_ERROR:.0e} "
            f"of its value; use |{name}| >= {2.0**-frac / (2 * MAX_PARAM_QUANTIZATION_ERROR):.3g} or 0")
    return int(raw)


def quantize_signal(name: str, values) -> tuple[np.ndarray, np.ndarray]:
    """SI signal values -> (int32 Q-format array, clipped mask).

    Rounds to nearest (ties to even), saturates to +-INT32_MAX (never wraps) and
    maps non-finite values to JLQ_INVALID (jlh_quantize, the bank's quantizer).
    """
    si = np.ascontiguousarray(values, dtype=np.float64)
    raw = np.empty(si.shape, dtype=np.int32)
    clipped = np.empty(si.shape, dtype=np.uint32)
    lib.jlh_quantize(si.size, ffi.from_buffer("double[]", si), _SCALE[name],
                     ffi.from_buffer("int32_t[]", raw), ffi.from_buffer("uint32_t[]", clipped))
    return raw, clipped != 0


def _struct_dtype(ctype_name: str) -> np.dtype:
    """numpy dtype laid out exactly like the C struct (offsets from cffi)."""
    ctype = ffi.typeof(ctype_name)
    to_numpy = {"double": "f8", "int32_t": "i4", "uint32_t": "u4"}
    names, formats, offsets = [], [], []
    for name, fld in ctype.fields:
        names.append(name)
        formats.append(to_numpy[fld.type.cname])
        offsets.append(fld.offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                     "itemsize": ffi.sizeof(ctype)})


class LawOutput(NamedTuple):
    """One cycle's result of one joint, in SI units (a tuple: cheap once a cycle)."""

    tau_m_nm: float
    q1d_rad: float
    q1_dot_rad_per_s: float
    tau_dot_nm_per_s: float
    q2_error_rad: float
    flags: int

    @property
    def valid(self) -> bool:
        return not self.flags & FLAG_INVALID_INPUT

    @property
    def saturated(self) -> bool:
        return bool(self.flags & FLAG_SATURATED)


def quantize_scalar(name: str, value: float) -> tuple[int, bool]:
    """One SI signal value -> (Q-format int, clipped): ``quantize_signal`` for a scalar,
    bit for bit, in plain Python (numpy costs microseconds per scalar)."""
    scaled = value * _SCALE[name]
    if scaled != scaled or scaled in _INFINITIES:
        return JLQ_INVALID, False
    if scaled > INT32_MAX:
        return INT32_MAX, True
    if scaled < -INT32_MAX:
        return -INT32_MAX, True
    return round(scaled), False     # half to even, as np.rint; |scaled| <= INT32_MAX here


_INFINITIES = (math.inf, -math.inf)


class JointLawBank:
    """n independent joint laws stepped by one C call per cycle.

    Inputs and outputs are numpy arrays of length n in SI units; the raw
    kernel structs are exposed as numpy structured views (``raw_inputs``,
    ``raw_outputs``) for bit-exact work with the fixed variant.
    """

    def __init__(self, configs: Sequence[LawConfig], variant: str = "float"):
        if variant not in VARIANTS:
            raise ParameterError(f"variant = {variant!r}: must be one of {VARIANTS}")
        if len(configs) == 0:
            raise ParameterError("JointLawBank needs at least one LawConfig")
        self.variant = variant
        self.n = len(configs)
        prefix = "jlq" if variant == "fixed" else "jlf"
        self._prefix = prefix
        self._step_n = getattr(lib, f"{prefix}_step_n")
        self._reset = getattr(lib, f"{prefix}_reset")
        self._switch = getattr(lib, f"{prefix}_switch_gains")
        self._params = ffi.new(f"{prefix}_params_t[{self.n}]")
        self._states = ffi.new(f"{prefix}_state_t[{self.n}]")
        self._inputs = ffi.new(f"{prefix}_input_t[{self.n}]")
        self._outputs = ffi.new(f"{prefix}_output_t[{self.n}]")
        self.raw_params = np.frombuffer(ffi.buffer(self._params), dtype=_struct_dtype(f"{prefix}_params_t"))
        self.raw_states = np.frombuffer(ffi.buffer(self._states), dtype=_struct_dtype(f"{prefix}_state_t"))
        self.raw_inputs = np.frombuffer(ffi.buffer(self._inputs), dtype=_struct_dtype(f"{prefix}_input_t"))
        self.raw_outputs = np.frombuffer(ffi.buffer(self._outputs), dtype=_struct_dtype(f"{prefix}_output_t"))
        self._signals = np.zeros((len(INPUT_FIELDS), self.n))
        self._scales = np.array([[_SCALE[name]] for name in INPUT_FIELDS])
        # the fixed cycle's conversions in C (jlh_*), on buffers made once
        self._signals_c = ffi.from_buffer("double[]", self._signals)
        self._scales_c = ffi.new("double[]", [_SCALE[name] for name in INPUT_FIELDS])
        self._lsbs_c = ffi.new("double[]", [_LSB[name] for name in OUTPUT_FIELDS])
        self._configs: list[LawConfig] = [None] * self.n  # type: ignore[list-item]
        for i, config in enumerate(configs):
            self.set_config(i, config)
        self.reset()

    @property
    def configs(self) -> tuple[LawConfig, ...]:
        return tuple(self._configs)

    def set_config(self, joint: int, config: LawConfig) -> None:
        """Replace one joint's gains/limits between cycles; filter state is kept.

        Validated and converted completely before anything is written, so a
        refused config leaves the running one untouched.
        """
        values = config.kernel_values()
        if self.variant == "fixed":
            values = {name: to_fixed_param(name, v) for name, v in values.items()}
        new = ffi.new(f"{self._prefix}_params_t *")
        for name, v in values.items():
            setattr(new, name, v)
        # the running law switches bumplessly (nothing happens before its first cycle)
        self._switch(self._params + joint, new, self._states + joint)
        ffi.memmove(self._params + joint, new, ffi.sizeof(new[0]))
        self._configs[joint] = config

    def reset(self) -> None:
        """Forget filter state: the next sample primes the derivatives."""
        for i in range(self.n):
            self._reset(self._states + i)

    def step_raw(self) -> np.ndarray:
        """Run one cycle on whatever is in ``raw_inputs``; returns ``raw_outputs``."""
        self._step_n(self.n, self._params, self._states, self._inputs, self._outputs)
        return self.raw_outputs

    def step(self, q1_rad, q2_rad, tau_nm, q2d_rad, gravity_nm,
             q2d_dot_rad_per_s=0.0) -> dict[str, np.ndarray]:
        """One cycle for all joints; returns SI arrays keyed by output field plus ``flags``.
        ``q2d_dot_rad_per_s``: velocity feed-forward (0: the paper's law (6))."""
        signals = (q1_rad, q2_rad, tau_nm, q2d_rad, gravity_nm, q2d_dot_rad_per_s)
        inputs = self.raw_inputs
        for name, values in zip(INPUT_FIELDS, signals):
            if np.shape(values) not in ((self.n,), ()):
                raise ParameterError(f"{name}: expected {self.n} values, got shape {np.shape(values)}")
        if self.variant == "fixed":
            # quantize_signal's rounding for the six signals, then raw * LSB back, in C
            x = self._signals
            for i, values in enumerate(signals):
                x[i] = values
            flags = np.empty(self.n, dtype=np.uint32)
            flags_c = ffi.from_buffer("uint32_t[]", flags)
            lib.jlh_quantize_inputs(self.n, self._signals_c, self._scales_c, self._inputs, flags_c)
            self._step_n(self.n, self._params, self._states, self._inputs, self._outputs)
            si = np.empty((len(OUTPUT_FIELDS), self.n))
            lib.jlh_outputs_to_si(self.n, self._outputs, self._lsbs_c,
                                  ffi.from_buffer("double[]", si), flags_c)
            result = dict(zip(OUTPUT_FIELDS, si))
            result["flags"] = flags
            return result
        for name, values in zip(INPUT_FIELDS, signals):
            inputs[name] = values
        out = self.step_raw()
        result = {name: out[name].copy() for name in OUTPUT_FIELDS}
        result["flags"] = out["flags"].copy()
        return result


class JointLaw:
    """One joint's law: the scalar API a joint DSP node uses.

    Validation and parameter conversion are the bank's; the cycle itself goes
    straight through cffi to ``jl*_step`` on the bank's first struct, with no
    numpy: a few microseconds a cycle.
    """

    def __init__(self, config: LawConfig, variant: str = "float"):
        self._bank = b = JointLawBank([config], variant)
        self._fixed = variant == "fixed"
        self._step_one = lib.jlq_step if self._fixed else lib.jlf_step
        self._c = (b._params, b._states, b._inputs, b._outputs)
        self._in, self._out = b._inputs[0], b._outputs[0]
        if self._fixed:
            self._wire = ffi.new("jlw_cycle_t *")
            self._motor = ffi.new("unsigned char[]", MOTOR_TORQUE_LENGTH)
            self._status = ffi.new("unsigned char[]", STATUS_LENGTH)
            self._motor_bytes, self._status_bytes = ffi.buffer(self._motor), ffi.buffer(self._status)

    @property
    def variant(self) -> str:
        return self._bank.variant

    @property
    def config(self) -> LawConfig:
        return self._bank.configs[0]

    def set_config(self, config: LawConfig) -> None:
        """New gains take effect on the next step; no jump from stale filter state."""
        self._bank.set_config(0, config)

    def reset(self) -> None:
        self._bank.reset()

    def step(self, q1_rad: float, q2_rad: float, tau_nm: float, q2d_rad: float,
             gravity_nm: float, q2d_dot_rad_per_s: float = 0.0) -> LawOutput:
        if not self._fixed:
            i = self._in
            i.q1, i.q2, i.tau, i.q2d, i.g = q1_rad, q2_rad, tau_nm, q2d_rad, gravity_nm
            i.q2d_dot = q2d_dot_rad_per_s
            self._step_one(*self._c)
            o = self._out
            return LawOutput(o.tau_m, o.q1d, o.q1_dot, o.tau_dot, o.q2_error, o.flags)
        q = quantize_scalar
        (q1, c1), (q2, c2), (tau, c3) = q("q1", q1_rad), q("q2", q2_rad), q("tau", tau_nm)
        (q2d, c4), (g, c5) = q("q2d", q2d_rad), q("g", gravity_nm)
        v, c6 = q("q2d_dot", q2d_dot_rad_per_s)
        out = self.step_fixed(q1, q2, tau, q2d, g, v)
        if c1 or c2 or c3 or c4 or c5 or c6:
            out = out._replace(flags=out.flags | FLAG_INPUT_CLIPPED)
        return out

    def step_fixed(self, q1: int, q2: int, tau: int, q2d: int, g: int,
                   q2d_dot: int = 0) -> LawOutput:
        """Fixed variant: one cycle on Q-format int32 inputs (the wire already carries
        positions in Q7.24 and plant torques in Q15.16), the result in SI units.  The
        caller guarantees int32 values (``step_raw`` checks them)."""
        i = self._in
        i.q1, i.q2, i.tau, i.q2d, i.g, i.q2d_dot = q1, q2, tau, q2d, g, q2d_dot
        self._step_one(*self._c)
        return self._fixed_output()

    def _fixed_output(self) -> LawOutput:
        """The fixed kernel's last output struct in SI units."""
        o, lsb = self._out, _LSB
        return LawOutput(o.tau_m * lsb["tau_m"], o.q1d * lsb["q1d"], o.q1_dot * lsb["q1_dot"],
                         o.tau_dot * lsb["tau_dot"], o.q2_error * lsb["q2_error"], o.flags)

    def step_wire(self, sensors: bytes, cycle16: int, state: int, refused: int, q2d: int,
                  g: int, host_flags: int = 0, q2d_dot: int = 0) -> tuple[LawOutput, bytes, bytes]:
        """Fixed variant: one cycle on a received SENSORS payload (``jlw_step``):
        (result in SI units, MOTOR_TORQUE payload, STATUS payload).  ``refused``:
        ``WIRE_REFUSED_*`` bits of readings the caller judged implausible; ``q2d``
        (Q7.24), ``g`` (Q15.16) and ``q2d_dot`` (Q11.20) as the law follows them; the
        caller guarantees 16 payload bytes and int32 values."""
        w = self._wire
        w.cycle16, w.state, w.refused, w.q2d, w.g, w.host_flags = (cycle16, state, refused,
                                                                   q2d, g, host_flags)
        w.q2d_dot = q2d_dot
        p, st, _i, outs = self._c
        lib.jlw_step(p, st, sensors, w, self._motor, self._status, outs)
        return self._fixed_output(), self._motor_bytes[:], self._status_bytes[:]

    def step_raw(self, q1: int, q2: int, tau: int, q2d: int, g: int,
                 q2d_dot: int = 0) -> dict[str, int]:
        """Fixed variant only: one cycle on Q-format integers, bit-exact."""
        if self.variant != "fixed":
            raise ParameterError("step_raw takes Q-format integers: only for variant='fixed'")
        row = self._bank.raw_inputs[0]
        for name, v in zip(INPUT_FIELDS, (q1, q2, tau, q2d, g, q2d_dot)):
            if not -2**31 <= int(v) <= INT32_MAX:
                raise ParameterError(f"{name} = {v}: not an int32")
            row[name] = int(v)
        out = self._bank.step_raw()[0]
        return {name: int(out[name]) for name in (*OUTPUT_FIELDS, "flags")}
