"""The joint's fixed-point cycle on wire payloads (c_kernels/joint_wire.c): the bytes
it writes are the codec's (robot_bus.protocol) for the same cycle, and the kernel it
steps is jlq_step on the received integers."""
import random

import numpy as np
import pytest

from c_kernels._joint_law import lib
from joint_dsp.kernel import (FLAG_INPUT_CLIPPED, JLQ_INVALID, WIRE_REFUSED_Q1,
                              WIRE_REFUSED_Q2, WIRE_REFUSED_TAU, JointLaw)
from robot_bus import protocol as p
from robot_bus.frames import LAYOUTS
from test_kernel import CONFIG

INT32 = (-2**31, 2**31 - 1)


def test_the_c_layout_header_is_the_frame_tables():
    """joint_wire.c reads and writes payloads through frame_layout.h: the committed
    header is what tools/make_dbc.py generates from the table the codec uses."""
    from test_protocol import ROOT, _make_dbc
    header = (ROOT / "c_kernels" / "frame_layout.h").read_text()
    assert header == _make_dbc().render_c_header(), \
        "c_kernels/frame_layout.h is out of date: run python tools/make_dbc.py"
    defines = dict(line.split(None, 2)[1:] for line in header.splitlines()
                   if line.startswith("#define FRAME_") and line.count(" ") >= 2)
    assert int(defines["FRAME_STATUS_LENGTH"]) == p.STATUS_LENGTH
    assert int(defines["FRAME_SENSORS_TAU_OFFSET"]) == 12
    assert int(defines["FRAME_STATUS_TAU_COUNTS_PER_NM"]) * p.BUS_TORQUE_LSB_NM == \
        pytest.approx(1.0)
    assert JLQ_INVALID == p.INVALID_INT32


def codec_status_torque(raw: np.ndarray) -> np.ndarray:
    """What the codec makes of a Q15.16 torque in STATUS, vectorized: the float
    tau / 0.01 N m, half to even, saturated (robot_bus.protocol._measurement_raw)."""
    scaled = (raw.astype(np.float64) * p.PLANT_TORQUE_LSB_NM) / p.BUS_TORQUE_LSB_NM
    return np.clip(np.rint(scaled), -32767, 32767).astype(np.int64)


def test_status_torque_is_the_codecs_rounding_everywhere_it_matters():
    # every exact tie (tau * 25 = 8192 mod 16384) in the unsaturated range, its
    # neighbours, the saturation edges, and a dense stride over the whole range
    edge = int(32767.5 * 65536 / 100) + 2
    tie0 = 8192 * pow(25, -1, 16384) % 16384
    ties = np.arange(tie0 - (edge // 16384 + 1) * 16384, edge, 16384)
    raws = np.unique(np.concatenate([ties - 1, ties, ties + 1, np.arange(-edge, edge, 97),
                                     [INT32[0] + 1, INT32[1], -edge, edge, 0, 1, -1]]))
    raws = raws[(raws > INT32[0]) & (raws <= INT32[1])]
    got = np.array([lib.jlw_status_torque(int(r)) for r in raws])
    assert np.array_equal(got, codec_status_torque(raws))
    # and the vectorized reference is the codec itself, on a sample
    for r in random.Random(3).sample(list(raws), 300) + list(ties[:50]):
        payload = p.encode_status(0, p.JointState.OPERATIONAL, 0, 0.0, 0.0,
                                  int(r) * p.PLANT_TORQUE_LSB_NM)
        assert p.decode_status(payload).tau_m_raw == lib.jlw_status_torque(int(r))


def random_sensors(rng: random.Random, cycle16: int) -> bytes:
    def reading(lo, hi):
        return rng.choice([rng.randint(lo, hi), rng.randint(lo, hi), rng.randint(lo, hi),
                           JLQ_INVALID, INT32[1], -INT32[1]])
    return LAYOUTS["SENSORS"].struct.pack(cycle16, rng.choice([0, 1, 2, 3]), 0,
                                          reading(-2**25, 2**25), reading(-2**25, 2**25),
                                          reading(-200 * 65536, 200 * 65536))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_wire_cycle_answers_what_the_codec_would_for_the_same_law_step(seed):
    """Against the path it replaces: jlq_step on the decoded integers (step_fixed), its
    result put on the wire by the codec's encoders."""
    rng = random.Random(seed)
    wire, twin = JointLaw(CONFIG, "fixed"), JointLaw(CONFIG, "fixed")
    q2_target = 0.0
    for k in range(2000):
        cycle16 = (seed * 40000 + k) & 0xFFFF
        data = random_sensors(rng, cycle16)
        sensors = p.decode_sensors(data)
        refused = rng.choice([0] * 6 + [WIRE_REFUSED_Q1, WIRE_REFUSED_Q2, WIRE_REFUSED_TAU, 7])
        q2_target += rng.gauss(0.0, 1e-3)
        q2d = round(q2_target * 2**24)
        g = rng.randint(-100 * 65536, 100 * 65536)
        state = rng.choice([p.JointState.OPERATIONAL, p.JointState.HOLD])
        host_flags = rng.choice([0, 0, FLAG_INPUT_CLIPPED])
        if rng.random() < 0.01:
            wire.reset(), twin.reset()

        out, motor, status = wire.step_wire(data, cycle16, int(state), refused, q2d, g,
                                            host_flags)

        q1 = JLQ_INVALID if refused & WIRE_REFUSED_Q1 else sensors.q1_raw
        q2 = JLQ_INVALID if refused & WIRE_REFUSED_Q2 else sensors.q2_raw
        tau = JLQ_INVALID if refused & WIRE_REFUSED_TAU else sensors.tau_raw
        ref = twin.step_fixed(q1, q2, tau, q2d, g)
        ref = ref._replace(flags=ref.flags | host_flags)
        assert out == ref
        q2_si = float("nan") if q2 == JLQ_INVALID else sensors.q2_rad
        tau_si = float("nan") if tau == JLQ_INVALID else sensors.tau_nm
        assert motor == p.encode_motor_torque(cycle16, ref.flags, 0, ref.tau_m_nm)
        assert status == p.encode_status(cycle16, state, ref.flags, q2_si, tau_si,
                                         ref.tau_m_nm)
