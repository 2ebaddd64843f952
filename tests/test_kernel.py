"""The joint law through its Python layer: against an independent evaluation of
eqs. (6), (7), (17), fixed point against float within a bound derived from the
Q formats, saturation, invalid input, priming and gain changes."""
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from joint_dsp.errors import ParameterError
from joint_dsp.gains import JointGains
from joint_dsp.kernel import (FLAG_INPUT_CLIPPED, FLAG_INVALID_INPUT, FLAG_NOT_PRIMED,
                              FLAG_SATURATED, JLQ_INVALID, FrictionCompensation, JointLaw,
                              JointLawBank, LawConfig, lsb, quantize_signal, to_fixed_param)

# Table 1, axis 2, with state-feedback gains of the size the designs give.
K = 1.4e4
GAINS = JointGains(kp_nm_per_rad=2.2e4, kd_nms_per_rad=350.0, kt_nm_per_rad=1.1e4,
                   ks_nms_per_rad=90.0)
FRICTION = FrictionCompensation(coulomb_nm=2.0, torque_dependent=0.01,
                                viscous_nms_per_rad=41.995, velocity_band_rad_per_s=2e-3)
CONFIG = LawConfig(gains=GAINS, stiffness_nm_per_rad=K, motor_torque_limit_nm=176.0,
                   friction_compensation=FRICTION, derivative_filter_s=5e-4, period_s=1e-3)


class ReferenceLaw:
    """Eqs. (6), (7), (17) written out again, independently of the C source."""

    def __init__(self, config: LawConfig):
        self.c = config
        self.primed = False
        self.q1_prev = self.tau_prev = self.q1_dot = self.tau_dot = 0.0

    def step(self, q1, q2, tau, q2d, g):
        c, gains, fc = self.c, self.c.gains, self.c.friction_compensation
        k = c.stiffness_nm_per_rad
        tf, t = c.derivative_filter_s, c.period_s
        if self.primed:
            # backward-Euler discretization of s / (Tf s + 1), eq. (7)
            self.q1_dot = (tf * self.q1_dot + (q1 - self.q1_prev)) / (tf + t)
            self.tau_dot = (tf * self.tau_dot + (tau - self.tau_prev)) / (tf + t)
        self.primed = True
        self.q1_prev, self.tau_prev = q1, tau
        q1d = q2d + g / k                                              # (17)
        sign = min(1.0, max(-1.0, self.q1_dot / fc.velocity_band_rad_per_s))
        friction = ((fc.coulomb_nm + fc.torque_dependent * abs(tau)) * sign
                    + fc.viscous_nms_per_rad * self.q1_dot)           # (4)
        tau_m = (gains.kp_nm_per_rad * (q1d - q1) - gains.kd_nms_per_rad * self.q1_dot
                 - gains.kt_nm_per_rad / k * tau - gains.ks_nms_per_rad / k * self.tau_dot
                 + (k + gains.kt_nm_per_rad) / k * g + friction)      # (6)
        return max(-c.motor_torque_limit_nm, min(c.motor_torque_limit_nm, tau_m)), q1d


def random_walk(rng, n, tau_step_nm=0.5, q_step_rad=2e-3):
    """A plausible sensor sequence: slow link motion, torque near gravity load."""
    q2 = np.cumsum(rng.uniform(-q_step_rad, q_step_rad, n)) + rng.uniform(-2, 2)
    tau = np.cumsum(rng.uniform(-tau_step_nm, tau_step_nm, n)) + rng.uniform(-100, 100)
    q1 = q2 + tau / K
    q2d = q2 + rng.uniform(-2e-3, 2e-3, n)
    g = np.clip(tau + rng.uniform(-5, 5, n), -105.1, 105.1)
    return q1, q2, tau, q2d, g


def test_float_kernel_matches_independent_evaluation():
    rng = np.random.default_rng(1)
    law, ref = JointLaw(CONFIG, "float"), ReferenceLaw(CONFIG)
    worst = 0.0
    for sample in zip(*random_walk(rng, 3000)):
        out = law.step(*sample)
        tau_m, q1d = ref.step(*sample)
        worst = max(worst, abs(out.tau_m_nm - tau_m))
        assert out.q1d_rad == pytest.approx(q1d, abs=1e-15)
    assert worst < 1e-9


class FixedPointErrorBound:
    """|tau_m(fixed) - tau_m(float)| bound from the Q formats (docs/kernel.md).

    Both variants get the same, exactly representable inputs, so the
    difference comes only from parameters rounded to their formats (delta_p)
    and from rounding each product to its result format (half an LSB each).
    The derivative errors propagate through the filter recursion:
      E_v(k) <= a E_v(k-1) + |delta_a| |v(k-1)| + |delta_b| |dx| + 2 * LSB_v / 2.
    """

    def __init__(self, config: LawConfig):
        si = config.kernel_values()
        self.p = si
        self.dp = {name: abs(to_fixed_param(name, v) * lsb(name) - v) for name, v in si.items()}
        self.pq = {name: abs(to_fixed_param(name, v) * lsb(name)) for name, v in si.items()}
        self.e_v1 = self.e_vt = 0.0
        self.half16 = lsb("tau_m") / 2

    def step(self, ref: ReferenceLaw, v1_prev, vt_prev, dq1, dtau, q1, tau, q2d, g, primed):
        p, dp, pq = self.p, self.dp, self.pq
        if primed:
            self.e_v1 = (pq["filter_a"] * self.e_v1 + dp["filter_a"] * abs(v1_prev)
                         + dp["filter_b"] * abs(dq1) + lsb("q1_dot"))
            self.e_vt = (pq["filter_a"] * self.e_vt + dp["filter_a"] * abs(vt_prev)
                         + dp["filter_b"] * abs(dtau) + lsb("tau_dot"))
        v1, vt = ref.q1_dot, ref.tau_dot
        e1 = q2d + g * p["compliance"] - q1
        e_e1 = abs(g) * dp["compliance"] + lsb("q1d") / 2
        ramp = min(1.0, max(-1.0, v1 * p["friction_inv_band"]))
        e_ramp = pq["friction_inv_band"] * self.e_v1 + dp["friction_inv_band"] * abs(v1) + 2**-31
        coul = pq["friction_coulomb"] + pq["friction_mu"] * abs(tau)
        e_coul = dp["friction_coulomb"] + dp["friction_mu"] * abs(tau) + self.half16
        return (pq["kp"] * e_e1 + dp["kp"] * abs(e1)
                + pq["kd"] * self.e_v1 + dp["kd"] * abs(v1)
                + dp["kt_over_k"] * (abs(tau) + abs(g))
                + pq["ks_over_k"] * self.e_vt + dp["ks_over_k"] * abs(vt)
                + coul * e_ramp + e_coul * abs(ramp)
                + pq["friction_viscous"] * self.e_v1 + dp["friction_viscous"] * abs(v1)
                + 8 * self.half16 + dp["tau_max"])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1),
       # gains of realistic size: 0 or well above each Q format's resolution
       kp=st.floats(1e3, 1e5), kd=st.one_of(st.just(0.0), st.floats(5.0, 2e3)),
       kt=st.one_of(st.just(0.0), st.floats(-5e3, -50.0), st.floats(50.0, 3e4)),
       ks=st.one_of(st.just(0.0), st.floats(0.01, 300.0)), tf=st.sampled_from([0.0, 2e-4, 5e-4, 2e-3]),
       friction=st.booleans())
def test_fixed_matches_float_within_q_format_bound(seed, kp, kd, kt, ks, tf, friction):
    # a limit high enough that saturation does not hide differences
    config = LawConfig(gains=JointGains(kp, kd, kt, ks), stiffness_nm_per_rad=K,
                       motor_torque_limit_nm=5000.0, derivative_filter_s=tf,
                       friction_compensation=FRICTION if friction else FrictionCompensation())
    rng = np.random.default_rng(seed)
    # identical, exactly representable inputs for both variants
    signals = [quantize_signal(name, x)[0] * lsb(name)
               for name, x in zip(("q1", "q2", "tau", "q2d", "g"), random_walk(rng, 400))]
    fixed, ref = JointLaw(config, "fixed"), ReferenceLaw(config)
    bound = FixedPointErrorBound(config)
    worst_ratio, saturated = 0.0, 0
    for k, (q1, q2, tau, q2d, g) in enumerate(zip(*signals)):
        v1_prev, vt_prev, primed = ref.q1_dot, ref.tau_dot, ref.primed
        dq1, dtau = q1 - ref.q1_prev, tau - ref.tau_prev
        expected, _ = ref.step(q1, q2, tau, q2d, g)
        got = fixed.step(q1, q2, tau, q2d, g)
        limit = bound.step(ref, v1_prev, vt_prev, dq1, dtau, q1, tau, q2d, g, primed)
        err = abs(got.tau_m_nm - expected)
        assert err <= limit, f"cycle {k}: |fixed - float| = {err:.3e} N m > bound {limit:.3e}"
        worst_ratio = max(worst_ratio, err / limit)
        saturated += bool(got.flags & FLAG_SATURATED)
    assert saturated < 40  # the comparison is about the unsaturated law
    assert limit < 0.05  # the bound itself is small against the torque range


def test_fixed_saturates_instead_of_wrapping_at_extreme_inputs():
    law = JointLaw(CONFIG, "fixed")
    # far beyond Q7.24: the host clips and flags, the kernel saturates tau_m
    out = law.step(q1_rad=-1e6, q2_rad=0.0, tau_nm=0.0, q2d_rad=1e6, gravity_nm=0.0)
    assert out.tau_m_nm == pytest.approx(176.0, abs=lsb("tau_m"))
    assert out.flags & FLAG_SATURATED and out.flags & FLAG_INPUT_CLIPPED
    out = law.step(q1_rad=1e6, q2_rad=0.0, tau_nm=0.0, q2d_rad=-1e6, gravity_nm=0.0)
    assert out.tau_m_nm == pytest.approx(-176.0, abs=lsb("tau_m"))
    # raw extremes straight into the kernel: still the right sign, never wrapped
    raw = JointLaw(CONFIG, "fixed")
    r = raw.step_raw(q1=-(2**31 - 1), q2=0, tau=0, q2d=2**31 - 1, g=0)
    assert r["tau_m"] == to_fixed_param("tau_max", 176.0)
    r = raw.step_raw(q1=2**31 - 1, q2=0, tau=2**31 - 1, q2d=-(2**31 - 1), g=-(2**31 - 1))
    assert r["tau_m"] == -to_fixed_param("tau_max", 176.0)


@pytest.mark.parametrize("variant", ["float", "fixed"])
def test_float_saturation_at_motor_limit(variant):
    law = JointLaw(CONFIG, variant)
    out = law.step(0.0, 0.0, 0.0, 0.5, 0.0)  # 0.5 rad error * 2.2e4 >> 176 N m
    assert out.tau_m_nm == pytest.approx(176.0, abs=1e-4) and out.saturated


@pytest.mark.parametrize("variant", ["float", "fixed"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_invalid_input_gives_zero_torque_flag_and_reprimes(variant, bad):
    law = JointLaw(CONFIG, variant)
    ref = JointLaw(CONFIG, variant)
    for i in range(5):
        law.step(0.001 * i, 0.0, 1.0, 0.01, 0.0)
    out = law.step(0.005, 0.0, bad, 0.01, 0.0)
    assert out.tau_m_nm == 0.0 and out.flags & FLAG_INVALID_INPUT and not out.valid
    # next valid sample primes afresh: same result as a reset kernel
    again, fresh = law.step(0.006, 0.0, 1.0, 0.01, 0.0), ref.step(0.006, 0.0, 1.0, 0.01, 0.0)
    assert again.flags & FLAG_NOT_PRIMED
    assert again.tau_m_nm == fresh.tau_m_nm and again.q1_dot_rad_per_s == 0.0


def test_fixed_invalid_sentinel_from_host():
    raw, clipped = quantize_signal("tau", [1.0, math.nan, 1e9])
    assert raw[1] == JLQ_INVALID and clipped.tolist() == [False, False, True]
    assert raw[2] == 2**31 - 1


@pytest.mark.parametrize("variant", ["float", "fixed"])
def test_first_sample_primes_filter(variant):
    law = JointLaw(CONFIG, variant)
    out = law.step(1.0, 0.99, 140.0, 1.0, 0.0)  # a large first sample: no derivative kick
    assert out.flags & FLAG_NOT_PRIMED
    assert out.q1_dot_rad_per_s == 0.0 and out.tau_dot_nm_per_s == 0.0
    assert not law.step(1.0, 0.99, 140.0, 1.0, 0.0).flags & FLAG_NOT_PRIMED


@pytest.mark.parametrize("variant", ["float", "fixed"])
def test_a_hard_gain_change_acts_on_current_estimates(variant):
    """Variable gains (Fig. 7), switched hard (gain_switch_time_constant_s = 0): the step
    after a gain change equals the new gains applied to the unchanged estimates, i.e. a
    kernel that ran with the new gains all along produces the same tau_m (the estimates
    do not depend on the gains)."""
    old = replace(CONFIG, gain_switch_time_constant_s=0.0)
    new = LawConfig(gains=JointGains(1.2e4, 150.0, 4e3, 30.0), stiffness_nm_per_rad=K,
                    motor_torque_limit_nm=176.0, friction_compensation=FRICTION,
                    gain_switch_time_constant_s=0.0)
    switched, always_new = JointLaw(old, variant), JointLaw(new, variant)
    rng = np.random.default_rng(7)
    samples = list(zip(*random_walk(rng, 300, tau_step_nm=0.05, q_step_rad=1e-4)))
    for s in samples[:200]:
        switched.step(*s)
        always_new.step(*s)
    switched.set_config(new)
    for s in samples[200:]:
        a, b = switched.step(*s), always_new.step(*s)
        assert a.tau_m_nm == b.tau_m_nm


@pytest.mark.parametrize("variant", ["float", "fixed"])
def test_a_gain_change_is_bumpless_and_fades_to_the_new_gains(variant):
    """By default a switch carries the old gains' torque over: the law's output goes on
    from where the old gains had it, and the difference to a law that ran with the new
    gains all along (the gain terms' difference at the last cycle's signals) fades by
    exp(-T / T_sw) a cycle, T_sw = gain_switch_time_constant_s."""
    new = LawConfig(gains=JointGains(1.2e4, 150.0, 4e3, 30.0), stiffness_nm_per_rad=K,
                    motor_torque_limit_nm=176.0, friction_compensation=FRICTION)
    switched, always_old, always_new = (JointLaw(c, variant) for c in (CONFIG, CONFIG, new))
    rng = np.random.default_rng(7)
    samples = list(zip(*random_walk(rng, 300, tau_step_nm=0.05, q_step_rad=1e-4)))
    for s in samples[:200]:
        last = [law.step(*s).tau_m_nm for law in (switched, always_old, always_new)]
    offset = last[1] - last[2]          # what the gains made different, last cycle
    assert abs(offset) > 1.0            # a real jump to smooth
    switched.set_config(new)
    decay = math.exp(-new.period_s / new.gain_switch_time_constant_s)
    lsb_nm = 2.0 ** -16 if variant == "fixed" else 1e-9
    for n, s in enumerate(samples[200:]):
        a, b = switched.step(*s), always_new.step(*s)
        # rounding of the offset's fixed-point fade: a few LSB over 100 cycles
        assert a.tau_m_nm - b.tau_m_nm == pytest.approx(offset * decay ** n, abs=(n + 2) * lsb_nm)
    assert abs(a.tau_m_nm - b.tau_m_nm) < 0.01 * abs(offset)   # gone after 5 time constants


@pytest.mark.parametrize("variant", ["float", "fixed"])
def test_gain_change_at_rest_does_not_move_tau_m(variant):
    # at equilibrium (17) the D and S terms are zero: changing them changes nothing
    law = JointLaw(CONFIG, variant)
    g = 80.0
    q2d = 0.3
    sample = (q2d + g / K, q2d, g, q2d, g)
    for _ in range(50):
        before = law.step(*sample)
    law.set_config(LawConfig(gains=JointGains(GAINS.kp_nm_per_rad, 3 * GAINS.kd_nms_per_rad,
                                              GAINS.kt_nm_per_rad, 5 * GAINS.ks_nms_per_rad),
                             stiffness_nm_per_rad=K, motor_torque_limit_nm=176.0,
                             friction_compensation=FRICTION))
    after = law.step(*sample)
    assert after.tau_m_nm == pytest.approx(before.tau_m_nm, abs=2 * lsb("tau_m"))
    assert before.tau_m_nm == pytest.approx(g, abs=1e-3)  # holds exactly gravity, eq. (17)


def test_bank_equals_single_laws():
    rng = np.random.default_rng(3)
    configs = [CONFIG, LawConfig(gains=JointGains(5e3, 80.0, 0.0, 0.0), stiffness_nm_per_rad=5e3,
                                 motor_torque_limit_nm=50.0)]
    for variant in ("float", "fixed"):
        bank = JointLawBank(configs, variant)
        singles = [JointLaw(c, variant) for c in configs]
        for _ in range(100):
            x = [rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2), rng.uniform(-50, 50, 2),
                 rng.uniform(-1, 1, 2), rng.uniform(-50, 50, 2)]
            out = bank.step(*x)
            for j, law in enumerate(singles):
                assert out["tau_m"][j] == law.step(*(v[j] for v in x)).tau_m_nm


@pytest.mark.parametrize("field,value,match", [
    ("stiffness_nm_per_rad", -1.0, "stiffness_nm_per_rad.*> 0"),
    ("motor_torque_limit_nm", math.nan, "motor_torque_limit_nm.*finite"),
    ("derivative_filter_s", -1e-3, "derivative_filter_s.*>= 0"),
])
def test_bad_config_is_refused_with_the_field_named(field, value, match):
    kwargs = dict(gains=GAINS, stiffness_nm_per_rad=K, motor_torque_limit_nm=176.0)
    kwargs[field] = value
    with pytest.raises(ParameterError, match=match):
        JointLaw(LawConfig(**kwargs))


def test_nan_gain_refused_and_running_config_kept():
    law = JointLaw(CONFIG, "fixed")
    with pytest.raises(ParameterError, match="kd_nms_per_rad"):
        law.set_config(LawConfig(gains=JointGains(1e4, math.nan, 0.0, 0.0),
                                 stiffness_nm_per_rad=K, motor_torque_limit_nm=176.0))
    assert law.config is CONFIG


def test_unrepresentable_fixed_parameters_are_refused():
    with pytest.raises(ParameterError, match="does not fit.*Q23.8"):
        to_fixed_param("kp", 1e7)
    with pytest.raises(ParameterError, match="too small.*Q23.8"):
        to_fixed_param("kd", 1e-3)
    # stiffness below what compliance can hold: the message names the stiffness
    pd = JointGains(1e3, 50.0, 0.0, 0.0)
    with pytest.raises(ParameterError, match=r"compliance = 1 / stiffness_nm_per_rad.*Q-8\.39"):
        JointLaw(LawConfig(gains=pd, stiffness_nm_per_rad=100.0,
                           motor_torque_limit_nm=176.0), "fixed")
    JointLaw(LawConfig(gains=pd, stiffness_nm_per_rad=100.0, motor_torque_limit_nm=176.0),
             "float")  # fine in floating point


def test_fixed_variant_is_deterministic_bit_for_bit():
    rng = np.random.default_rng(11)
    samples = list(zip(*random_walk(rng, 500)))
    runs = []
    for _ in range(2):
        law = JointLaw(CONFIG, "fixed")
        runs.append([law.step(*s).tau_m_nm for s in samples])
    assert runs[0] == runs[1]


EDGES = [0.0, -0.0, 1e-9, -1e-9, 0.5 * 2**-24, 1.5 * 2**-24, 2.5 * 2**-24, -2.5 * 2**-24,
         127.99999994, 128.0, -128.0, 1e300, -1e300, math.inf, -math.inf, math.nan, 3.14159]


@pytest.mark.parametrize("name", ["q1", "tau", "g"])
def test_the_scalar_quantizer_is_the_array_quantizer_bit_for_bit(name):
    from joint_dsp.kernel import quantize_scalar
    rng = np.random.default_rng(3)
    values = EDGES + [x * 2.0 ** -Q for x in (0.5, 1.5, 2.5, -3.5) for Q in (16, 24)] + \
        list(rng.normal(0, 50, 500)) + list(rng.integers(-2**31, 2**31, 100) * 2.0 ** -16 + 2.0 ** -17)
    raw, clipped = quantize_signal(name, values)
    assert [quantize_scalar(name, v) for v in values] == list(zip(raw.tolist(), clipped.tolist()))


@pytest.mark.parametrize("variant", ["float", "fixed"])
def test_the_scalar_law_is_the_bank_bit_for_bit(variant):
    """JointLaw steps the kernel through cffi without numpy; JointLawBank through numpy
    views: the same outputs, flags included, on a walk with saturation, invalid and
    clipped inputs."""
    law, bank = JointLaw(CONFIG, variant), JointLawBank([CONFIG], variant)
    rng = np.random.default_rng(11)
    samples = list(zip(*random_walk(rng, 400, tau_step_nm=0.5, q_step_rad=3e-3)))
    samples[50] = (math.nan,) + samples[50][1:]
    samples[120] = samples[120][:2] + (1e9,) + samples[120][3:]
    samples[200] = samples[200][:3] + (4.0,) + samples[200][4:]       # saturates tau_m
    for s in samples:
        a = law.step(*s)
        b = bank.step(*(np.array([x]) for x in s))
        assert a == (b["tau_m"][0], b["q1d"][0], b["q1_dot"][0], b["tau_dot"][0],
                     b["q2_error"][0], b["flags"][0])
        assert all(type(x) is float for x in a[:5]) and type(a.flags) is int
    if variant == "fixed":
        # Q-format ints straight from the wire give what their SI values give
        by_si, by_raw = JointLaw(CONFIG, variant), JointLaw(CONFIG, variant)
        for s in samples[:100]:
            raw = [int(quantize_signal(n, [x])[0][0])
                   for n, x in zip(("q1", "q2", "tau", "q2d", "g"), s)]
            assert by_raw.step_fixed(*raw) == by_si.step(*s)
