"""Bus-time model against the Linux kernel's frame-length macros and the classic-CAN estimates
docs/protocol.md quotes."""
import math
import re

import pytest

from robot_bus import protocol
from robot_bus.bustime import (CLASSIC_DATA_LENGTHS, FD_DATA_LENGTHS, BusBudgetError,
                               BusTiming, check_budget, cycle_budget, frame_bits,
                               frame_time_s, plant_bus_budget, robot_bus_budget)


# --- include/linux/can/length.h (2023, Vincent Mailhol), written out independently ---------

def kernel_can_frame_bits(is_fd, is_eff, bitstuffing, intermission, data_len):
    """can_frame_bits() of the kernel header, macro for macro."""
    def bitstuffing_len(n):                       # __can_bitstuffing_len
        return n + (n - 1) // 4 if bitstuffing else n

    footer = 9                                    # CAN_FRAME_FOOTER_BITS
    imf = 3 if intermission else 0                # CAN_INTERMISSION_BITS
    if is_fd:                                     # __can_fd_frame_bits
        header = 41 if is_eff else 22             # CANFD_FRAME_HEADER_{EFF,SFF}_BITS
        crc = 28 if data_len <= 16 else 33        # CANFD_FRAME_CRC{17,21}_FIELD_BITS
        return bitstuffing_len(header + data_len * 8) + crc + footer + imf
    header = 39 if is_eff else 19                 # CAN_FRAME_HEADER_{EFF,SFF}_BITS
    return bitstuffing_len(header + data_len * 8 + 16) + footer + imf   # + CRC field


def kernel_can_frame_bytes(is_fd, is_eff, bitstuffing, data_len):
    return -(-kernel_can_frame_bits(is_fd, is_eff, bitstuffing, True, data_len) // 8)


def test_the_transcribed_kernel_formula_gives_the_kernels_max_lengths():
    # CAN_FRAME_LEN_MAX and CANFD_FRAME_LEN_MAX of the same header
    assert kernel_can_frame_bytes(False, True, False, 8) == 17
    assert kernel_can_frame_bytes(True, True, False, 64) == 75


# --- frame lengths ------------------------------------------------------------------

def test_classic_8_byte_standard_frame_is_135_bits_7400_frames_per_s():
    assert frame_bits(8, fd=False) == (135, 0)
    t = frame_time_s(8, BusTiming.classic(1_000_000))
    assert t == pytest.approx(135e-6)
    assert 7_400 <= 1 / t < 7_410           # ~7,400 worst-case 8-byte frames/s


@pytest.mark.parametrize("extended", [False, True])
@pytest.mark.parametrize("fd,lengths", [(False, CLASSIC_DATA_LENGTHS), (True, FD_DATA_LENGTHS)])
def test_total_bits_equal_the_kernels_worst_case(fd, lengths, extended):
    for n in lengths:
        kernel = kernel_can_frame_bits(fd, extended, True, True, n)
        nominal, data = frame_bits(n, fd=fd, extended=extended)
        assert nominal + data == kernel, n
        # without BRS (or classic) every bit is at the nominal rate
        assert frame_bits(n, fd=fd, extended=extended, brs=False) == (kernel, 0)
        if not fd:
            assert data == 0


@pytest.mark.parametrize("extended,arbitration", [(False, 17), (True, 36)])
def test_fd_brs_split_assigns_the_documented_fields(extended, arbitration):
    # nominal: SOF..BRS stuffed on its own, CRC delimiter, ACK, ACK delimiter, EOF, IMF
    nominal_expected = arbitration + (arbitration - 1) // 4 + 1 + 9 + 3
    for n in FD_DATA_LENGTHS:
        nominal, data = frame_bits(n, fd=True, extended=extended)
        assert nominal == nominal_expected
        assert data == kernel_can_frame_bits(True, extended, True, True, n) - nominal_expected


def test_frame_time_uses_each_phase_bit_rate():
    timing = BusTiming(1_000_000, 5_000_000)
    nominal, data = frame_bits(48, fd=True)
    assert (nominal, data) == (34, 518)
    assert frame_time_s(48, timing) == pytest.approx(34e-6 + 518 / 5e6)
    no_brs = BusTiming(1_000_000, 5_000_000, fd=True, brs=False)
    assert frame_time_s(48, no_brs) == pytest.approx(kernel_can_frame_bits(True, False, True, True, 48) * 1e-6)
    # a classic frame on an FD bus runs at the nominal rate
    assert frame_time_s(8, timing, fd=False) == pytest.approx(135e-6)
    assert frame_time_s(8, timing, extended=True) == pytest.approx(
        57e-6 + (kernel_can_frame_bits(True, True, True, True, 8) - 57) / 5e6)


# --- why CAN FD: the classic-CAN estimates -----------------------------------------

def test_design_classic_estimate_1_6_to_1_9_ms():
    # seven 8-byte command frames plus seven 8-byte status frames, classic 1 Mbit/s
    worst = 14 * kernel_can_frame_bits(False, False, True, True, 8) * 1e-6
    best = 14 * kernel_can_frame_bits(False, False, False, True, 8) * 1e-6
    assert (round(best * 1e3, 2), round(worst * 1e3, 2)) == (1.55, 1.89)
    assert 14 * frame_time_s(8, BusTiming.classic()) == pytest.approx(worst)


def test_design_fd_estimate_0_56_ms():
    # one 64-byte command plus seven 8-byte status frames at 1 / 5 Mbit/s
    t = frame_time_s(64, BusTiming()) + 7 * frame_time_s(8, BusTiming())
    assert t == pytest.approx(565.8e-6)


def test_classic_can_at_1_mbit_with_seven_axes_at_1_khz_is_refused():
    budget = robot_bus_budget(BusTiming.classic(1_000_000), period_s=1e-3, n_axes=7)
    # SYNC (4 B) + COMMAND as 8 x 8 B + 7 STATUS as 2 x 8 B each
    assert budget.bus_time_s == pytest.approx((95 + 8 * 135 + 14 * 135) * 1e-6)
    with pytest.raises(BusBudgetError) as err:
        check_budget(budget)
    msg = str(err.value)
    assert "3065.0 µs of bus time" in msg
    assert "306.5 % of the period" in msg
    assert "classic CAN at 1 Mbit/s" in msg
    assert "use CAN FD at 1 Mbit/s arbitration / 5 Mbit/s data (BRS): 670.4 µs (67.0 %), fits" in msg
    assert "a period of at least 3065.0 µs" in msg


def test_even_the_designs_fourteen_frame_classic_layout_does_not_fit():
    frames = (("COMMAND_AXIS", 8, False, 7), ("STATUS", 8, False, 7))
    budget = cycle_budget(frames, BusTiming.classic(), 1e-3)
    assert budget.bus_time_s == pytest.approx(1.89e-3)
    with pytest.raises(BusBudgetError, match=r"needs 1890\.0 µs"):
        check_budget(budget)


def test_fd_default_fits_the_1_ms_cycle():
    budget = check_budget(robot_bus_budget())
    rows = {r.name: r for r in budget.rows}
    assert [(r.name, r.count, r.data_bytes) for r in budget.rows] == [
        ("SYNC", 1, 4), ("COMMAND", 1, 64), ("STATUS", 7, 12)]
    assert rows["SYNC"].time_per_frame_s == pytest.approx(48.6e-6)
    # 64 data bytes: 34 arbitration bits at 1 Mbit/s, 678 data-phase bits at 5 Mbit/s
    assert rows["COMMAND"].time_per_frame_s == pytest.approx((34 / 1e6 + 678 / 5e6))
    assert rows["STATUS"].time_per_frame_s == pytest.approx(64.6e-6)
    assert budget.bus_time_s == pytest.approx(670.4e-6)
    assert budget.load_fraction == pytest.approx(0.6704)


def test_plant_bus_default_budget():
    budget = check_budget(plant_bus_budget())
    assert [(r.name, r.count, r.data_bytes) for r in budget.rows] == [
        ("SENSORS", 7, 16), ("MOTOR_TORQUE", 7, 8)]
    assert budget.load_fraction == pytest.approx(0.9044)
    with pytest.raises(BusBudgetError, match=r"limit 80\.0 %"):
        check_budget(budget, max_load_fraction=0.8)


def test_budgets_follow_the_protocol_cycle_tables():
    for build, cycle in ((robot_bus_budget, protocol.ROBOT_BUS_CYCLE),
                         (plant_bus_budget, protocol.PLANT_BUS_CYCLE)):
        budget = build(BusTiming())
        assert [(r.name, r.data_bytes, r.count) for r in budget.rows] == [
            (name, length, count) for name, length, _fd, count in cycle]


def test_status_count_follows_n_axes():
    budget = robot_bus_budget(n_axes=3)
    assert [r.count for r in budget.rows] == [1, 1, 3]
    assert [r.count for r in plant_bus_budget(n_axes=2).rows] == [2, 2]
    for bad in (0, 8, 2.0, True):
        with pytest.raises(BusBudgetError, match=r"n_axes .*accepted values are 1\.\.7"):
            robot_bus_budget(n_axes=bad)


def test_refusal_on_fd_suggests_a_data_bit_rate_that_fits():
    budget = robot_bus_budget(BusTiming(1_000_000, 2_000_000))
    with pytest.raises(BusBudgetError) as err:
        check_budget(budget)
    m = re.search(r"a data bit rate of at least ([\d.]+) Mbit/s", str(err.value))
    assert m, str(err.value)
    rate = round(float(m.group(1)) * 1e6)
    assert robot_bus_budget(BusTiming(1_000_000, rate)).fits()
    assert not robot_bus_budget(BusTiming(1_000_000, rate - 10_000)).fits()


def test_refusal_on_fd_without_brs_suggests_brs():
    with pytest.raises(BusBudgetError, match=r"CAN FD without BRS at 1 Mbit/s.*use CAN FD at "
                                             r"1 Mbit/s arbitration / 5 Mbit/s data \(BRS\)"):
        check_budget(robot_bus_budget(BusTiming(fd=True, brs=False)))


def test_minimum_period_in_the_message_fits():
    budget = robot_bus_budget(BusTiming.classic(500_000))
    with pytest.raises(BusBudgetError) as err:
        check_budget(budget, max_load_fraction=0.5)
    period_us = float(re.search(r"a period of at least ([\d.]+) µs", str(err.value)).group(1))
    check_budget(robot_bus_budget(BusTiming.classic(500_000), period_us * 1e-6 * 1.0001), 0.5)


def test_format_is_a_table_with_units():
    text = robot_bus_budget().format()
    assert "count" in text and "data [B]" in text and "per frame [µs]" in text
    assert "total [µs]" in text
    assert re.search(r"COMMAND\s+1\s+64\s+34 \+ 678\s+169\.6\s+169\.6", text)
    assert re.search(r"STATUS\s+7\s+12\s+34 \+ 153\s+64\.6\s+452\.2", text)
    assert "670.4" in text and "67.0 %" in text
    assert "COMMAND as 8 x 8 B" in robot_bus_budget(BusTiming.classic()).format()


# --- validation ---------------------------------------------------------------------

@pytest.mark.parametrize("kwargs,field", [
    (dict(nominal_bitrate_bps=0), "nominal_bitrate_bps"),
    (dict(nominal_bitrate_bps=-1), "nominal_bitrate_bps"),
    (dict(nominal_bitrate_bps=1e6), "nominal_bitrate_bps"),
    (dict(data_bitrate_bps=0), "data_bitrate_bps"),
    (dict(data_bitrate_bps=500_000), "data_bitrate_bps"),
    (dict(fd=False), "brs"),
    (dict(fd=1), "fd"),
])
def test_bus_timing_validation_names_field_and_accepted_values(kwargs, field):
    with pytest.raises(BusBudgetError, match=rf"BusTiming\.{field} .*accepted values"):
        BusTiming(**kwargs)


def test_valid_timings():
    assert BusTiming() == BusTiming(1_000_000, 5_000_000, True, True)
    assert BusTiming.classic(500_000) == BusTiming(500_000, 500_000, fd=False, brs=False)
    BusTiming(fd=True, brs=False)


def test_data_length_validation():
    with pytest.raises(BusBudgetError, match=r"data_len=9 is not a classic CAN data length "
                                             r"\(accepted: 0\.\.8 bytes\)"):
        frame_bits(9, fd=False)
    with pytest.raises(BusBudgetError, match=r"data_len=10 is not a CAN FD data length "
                                             r"\(accepted: 0\.\.8, 12, 16, 20, 24, 32, 48, 64"):
        frame_bits(10, fd=True)
    for bad in (-1, 65, 8.0, None):
        with pytest.raises(BusBudgetError):
            frame_bits(bad, fd=True)
    with pytest.raises(BusBudgetError, match="brs=True needs fd=True"):
        frame_bits(8, fd=False, brs=True)
    with pytest.raises(BusBudgetError, match="CAN FD frame cannot be sent on classic CAN"):
        frame_time_s(8, BusTiming.classic(), fd=True)
    with pytest.raises(BusBudgetError, match="not a CAN FD data length"):
        cycle_budget((("X", 13, True, 1),), BusTiming())


@pytest.mark.parametrize("period", [0, -1e-3, math.nan, math.inf, "1ms"])
def test_period_validation(period):
    with pytest.raises(BusBudgetError, match="period_s .*accepted values"):
        robot_bus_budget(period_s=period)


@pytest.mark.parametrize("fraction", [0, -0.1, 1.5, math.nan])
def test_max_load_fraction_validation(fraction):
    with pytest.raises(BusBudgetError, match="max_load_fraction"):
        check_budget(robot_bus_budget(), fraction)


def test_budget_error_is_a_robot_bus_error():
    assert issubclass(BusBudgetError, protocol.RobotBusError)
