"""Bad input from a hostile but fair user: one `error:` line and exit 2, never a traceback.

Scenario, drive, gains and run-configuration files, URDFs and the command-line
numbers; the project's YAML loader reads numbers in every spelling people
write; a gains file is validated at the period it runs at.  A hypothesis test
mutates valid documents of every schema and checks that loading returns a
valid object or raises one of the errors cli.py maps to exit 2.
"""
from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import HealthCheck, assume, given, settings, strategies as st

from joint_dsp.gains import JointGains, validate_gains
from joint_dsp.node import JointNodeConfig
from robot_bus.transport import bus_config
from robot_controller.central import joint_plant_linear
from robot_emu.cli import EXPECTED_ERRORS, main
from robot_emu.config import (MAX_DURATION_S, ConfigError, Scenario, default_scenario,
                              parse_gains_file, parse_scenario, parse_yaml, read_yaml)
from robot_emu.wiring import PreparedNodes, RunConfig
from robot_model import RobotModel, RobotModelError, parse_drives_yaml
from robot_model.yaml_loader import dump_yaml, load_yaml

ROOT = Path(__file__).resolve().parent.parent
URDF = ROOT / "robot_model" / "data" / "lwr7.urdf"
DRIVES = ROOT / "robot_model" / "data" / "lwr7_drives.yaml"
GAINS = ROOT / "robot_emu" / "data" / "lwr7_gains.yaml"
# Robust design of axis 1 at 8 Hz for a 0.25 ms loop: stable at 0.25 ms, unstable at 1 ms.
FAST_AXIS1_GAINS = (3846430.165397282, 43375.07961082091, 1052886.7711261036, -35954.12435729956)
GAIN_KEYS = ("kp_nm_per_rad", "kd_nms_per_rad", "kt_nm_per_rad", "ks_nms_per_rad")


@pytest.fixture(scope="module")
def model():
    return RobotModel.default()


def drives_doc():
    return load_yaml(DRIVES.read_text())


def gains_doc():
    return load_yaml(GAINS.read_text())


def fast_gains_doc(period_s):
    doc = gains_doc()
    doc["period_s"] = period_s
    doc["axes"][0].update(zip(GAIN_KEYS, FAST_AXIS1_GAINS))
    return doc


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


# ---- the YAML loader ---------------------------------------------------------------------
@pytest.mark.parametrize("text, value", [
    ("1e12", 1e12), ("1.4e4", 1.4e4), ("1E-3", 1e-3), ("+2.5e3", 2.5e3), ("-1.5e-2", -1.5e-2),
    ("1_000.5", 1000.5), ("1.4e+4", 1.4e4), (".5", 0.5), ("1.", 1.0), ("12e03", 12000.0),
])
def test_floats_load_as_floats_in_every_spelling(text, value):
    got = load_yaml(f"x: {text}")["x"]
    assert type(got) is float and got == value


@pytest.mark.parametrize("text, value", [("1000", 1000), ("-7", -7), ("1_000", 1000), ("0x1F", 31)])
def test_ints_stay_ints(text, value):
    got = load_yaml(f"x: {text}")["x"]
    assert type(got) is int and got == value


@pytest.mark.parametrize("text, value", [("'1e3'", "1e3"), ('"1.4e4"', "1.4e4"), ("1e", "1e"),
                                         ("e3", "e3"), ("1e3x", "1e3x")])
def test_quoted_and_non_numbers_stay_strings(text, value):
    assert load_yaml(f"x: {text}")["x"] == value


def test_inf_and_nan_load_and_the_validators_refuse_them(model):
    assert math.isinf(load_yaml("x: .inf")["x"]) and math.isnan(load_yaml("x: .nan")["x"])
    with pytest.raises(ConfigError, match=r"duration_s = nan"):
        parse_scenario(load_yaml("duration_s: .nan"), 7, "s.yaml")


def test_dump_quotes_strings_the_loader_would_read_as_numbers():
    doc = {"design": "1e3", "period_s": 1e-5, "n": 3, "name": "a1"}
    assert load_yaml(dump_yaml(doc)) == doc


def test_drive_file_with_1p4e4_loads_as_the_shipped_drives(model, tmp_path):
    text = DRIVES.read_text().replace("stiffness_nm_per_rad: 14000.0", "stiffness_nm_per_rad: 1.4e4")
    assert "1.4e4" in text
    path = tmp_path / "drives.yaml"
    path.write_text(text)
    assert RobotModel.from_files(URDF, path).drives == model.drives


# ---- scenario files ----------------------------------------------------------------------
@pytest.mark.parametrize("text, match", [
    ("moves: 5", r"moves = 5: must be a list"),
    ("seed: abc", r"seed = 'abc': must be an integer"),
    ("seed: -3", r"seed = -3: must be an integer from 0"),
    ("seed: 1e3", r"seed = 1000.0: must be an integer"),
    ("duration_s: 0.0001", r"duration_s = 0.0001: must be a number of seconds from 0.001"),
    ("duration_s: 1.0e+12", r"duration_s = 1000000000000.0: .* to 600 .*launch --hold"),
    ("duration_s: .inf", r"duration_s = inf"),
    ("initial_q2_deg: [a, b, c, d, e, f, g]", r"initial_q2_deg\[0\] = 'a'"),
    ("initial_q2_deg: 5", r"initial_q2_deg = 5: must list 7"),
    ("moves: [{kind: zigzag, axes: [1], target_deg: 1}]", r"moves\[0\]: kind = 'zigzag'"),
    ("moves: [{kind: 5, axes: [1], target_deg: 1}]", r"moves\[0\]: kind = 5"),
    ("moves: [{kind: step, axes: [1, 1], target_deg: 1}]", r"moves\[0\]: axes \[1, 1\] list an axis twice"),
    ("moves: [{kind: step, axes: [1], target_deg: [x]}]", r"moves\[0\]: target_deg\[0\] = 'x'"),
    ("moves: [{kind: ramp, axes: [1], target_deg: 1, duration_s: 1e9}]", r"moves\[0\]: duration_s"),
    ("moves: [5]", r"moves\[0\]: a move is a mapping"),
    ("gain_changes: 5", r"gain_changes = 5: must be a list"),
    ("variant: [1]", r"variant \[1\]: must be 'fixed' or 'float'"),
    ("friction: 1", r"friction = 1: must be true or false"),
    ("5: 1", r"unknown keys 5"),
    ("[1, 2]", r"a scenario is a mapping"),
])
def test_bad_scenario_is_a_config_error_naming_the_entry(text, match):
    with pytest.raises(ConfigError, match=match) as err:
        parse_scenario(load_yaml(text), 7, "s.yaml")
    assert str(err.value).startswith("s.yaml: ")


def test_scenario_target_outside_the_limits_names_the_file(model, tmp_path, capsys):
    path = tmp_path / "s.yaml"
    path.write_text("duration_s: 0.01\nmoves: [{kind: step, axes: [1], target_deg: 1e3}]\n")
    assert main(["simulate", "--config", str(path), "--quiet", "--out", str(tmp_path)]) == 2
    line = one_error_line(capsys)
    assert str(path) in line and "axis 1 set-point" in line and "outside its limits" in line


@pytest.mark.parametrize("args, match", [
    (["--duration-s", "inf"], r"--duration-s inf: must be a number of seconds"),
    (["--duration-s", "nan"], r"--duration-s nan: must be a number of seconds"),
    (["--duration-s", "700"], r"--duration-s 700.0: .* to 600"),
    (["--seed", "-3", "--sensor-noise"], r"--seed -3: must be an integer from 0"),
    (["--design", "pd", "--bandwidth-hz", "-1"], r"--bandwidth-hz -1: every bandwidth must be > 0"),
])
def test_bad_simulate_flags(args, match, tmp_path, capsys):
    assert main(["simulate", "--quiet", "--out", str(tmp_path), *args]) == 2
    import re
    assert re.search(match, one_error_line(capsys))


def test_scenario_that_is_not_text_is_refused(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_bytes(b"\xc0\xff\x00binary")
    with pytest.raises(ConfigError, match=r"is not UTF-8 text \(byte 0xc0 at offset 0\)"):
        read_yaml(path, "scenario")


# ---- drive files -------------------------------------------------------------------------
@pytest.mark.parametrize("field, value, accepted", [
    ("stiffness_nm_per_rad", 1e300, "in [1, 1e+08] N m/rad"),
    ("stiffness_nm_per_rad", 1e-300, "in [1, 1e+08] N m/rad"),
    ("motor_inertia_kgm2", 1e-300, "in [1e-06, 10000] kg m^2"),
    ("motor_inertia_kgm2", 1e300, "in [1e-06, 10000] kg m^2"),
    ("damping_nms_per_rad", 1e300, "in [0, 100000] N m s/rad"),
    ("viscous_friction_nms_per_rad", 1e300, "in [0, 100000] N m s/rad"),
    ("motor_torque_limit_nm", 1e300, "in [0.001, 100000] N m"),
    ("motor_encoder_counts_per_rad", 1e-300, "in [1, 1e+12] counts/rad"),
    ("torque_sensor_lsb_nm", 1e-300, "in [1e-09, 1000] N m"),
    ("max_velocity_rad_per_s", 1e300, "in [0.001, 1000] rad/s"),
    ("stiffness_nm_per_rad", 10**400, "in [1, 1e+08] N m/rad"),
    ("position_limits_rad", [-1e300, 1e300], "both in [-6.28319, 6.28319] rad"),
    ("stiffness_nm_per_rad", "1.4e4", "is not a number"),
])
def test_absurd_drive_values_are_refused_at_load_time(field, value, accepted):
    doc = drives_doc()
    doc["joints"][1][field] = value
    with pytest.raises(RobotModelError) as err:
        parse_drives_yaml(dump_yaml(doc), "d.yaml", [f"a{i}" for i in range(1, 8)])
    msg = str(err.value)
    assert msg.startswith("d.yaml: joint 'a2': ") and field in msg and accepted in msg, msg


def test_drive_combinations_that_break_the_numerics_are_refused(model):
    names = list(model.joint_names)
    doc = drives_doc()
    doc["joints"][1].update(stiffness_nm_per_rad=1e8, motor_inertia_kgm2=1e-3)
    with pytest.raises(RobotModelError, match=r"joint 'a2'.*sqrt\(k/J\) = 3.162e\+05 rad/s.*500 Hz"):
        parse_drives_yaml(dump_yaml(doc), "d.yaml", names)
    doc = drives_doc()
    doc["joints"][1].update(viscous_friction_nms_per_rad=1e5)
    with pytest.raises(RobotModelError, match=r"joint 'a2'.*damping rate of 2.252e\+04 1/s"):
        parse_drives_yaml(dump_yaml(doc), "d.yaml", names)
    # each drive fits by itself, but the light link 7 (m_77 = 0.014 kg m^2) makes a fast mode
    doc = drives_doc()
    doc["joints"][6].update(stiffness_nm_per_rad=1e6, motor_inertia_kgm2=1.0)
    drives = parse_drives_yaml(dump_yaml(doc), "d.yaml", names)
    with pytest.raises(RobotModelError, match=r"joint 'a7'.*link inertia m_ii = 0.014 kg m\^2"):
        model.with_drives(drives)


# ---- gains files -------------------------------------------------------------------------
def test_gains_file_for_another_period_is_refused_not_run_at_1ms(model):
    """The bypass: validated at the file's 0.25 ms, then run at 1 ms, where axis 1 is unstable."""
    plant = joint_plant_linear(model, 0)
    fast = JointGains(*FAST_AXIS1_GAINS)
    validate_gains(plant, fast, period_s=2.5e-4)          # fine at 0.25 ms ...
    with pytest.raises(ConfigError, match=r"g.yaml: period_s = 0.00025 s, but the joints run "
                                          r"every 0.001 s.*robot-emu gains --all --write"):
        parse_gains_file(fast_gains_doc(2.5e-4), model, "g.yaml")
    # ... and told to be for 1 ms, the file is validated at 1 ms and refused there
    with pytest.raises(ConfigError, match=r"axes\[0\] \(a1\).*unstable.*T = 0.001 s"):
        parse_gains_file(fast_gains_doc(1e-3), model, "g.yaml")


def test_gains_file_for_another_derivative_filter_is_refused(model):
    doc = gains_doc()
    doc["derivative_filter_s"] = 2e-3
    with pytest.raises(ConfigError, match=r"derivative_filter_s = 0.002 s, but the joints filter"):
        parse_gains_file(doc, model, "g.yaml")


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d["axes"][0].__setitem__("bandwidth_hz", "fast"), r"axes\[0\]: bandwidth_hz = 'fast'"),
    (lambda d: d["axes"][0].__setitem__("kp_nm_per_rad", 1e300), r"axes\[0\]: kp_nm_per_rad = 1e\+300: must be <= 1e\+12"),
    (lambda d: d["axes"][0].__setitem__("kt_nm_per_rad", 10**400), r"axes\[0\]: kt_nm_per_rad = 1000"),
    (lambda d: d.__setitem__("version", True), r"version True"),
    (lambda d: d.__setitem__("period", 1e-3), r"unknown keys 'period'"),
    (lambda d: d.__setitem__("period_s", "1ms"), r"period_s = '1ms': must be a finite number"),
    (lambda d: d.__setitem__("design", ["robust"]), r"design = \['robust'\]: must be a string"),
    (lambda d: d.__setitem__("axes", 5), r"'axes' must list 7 entries"),
])
def test_bad_gains_file_is_a_config_error_naming_the_entry(model, mutate, match):
    doc = gains_doc()
    mutate(doc)
    with pytest.raises(ConfigError, match=match):
        parse_gains_file(doc, model, "g.yaml", validate=False)


# ---- run configurations ------------------------------------------------------------------
@pytest.mark.parametrize("text, match", [
    ('{"scenario": 5}', r"run.json: field 'scenario' is a number; expected an object"),
    ('{"bus": "x"}', r"run.json: field 'bus' is a string"),
    ('{"pacing": 3}', r"run.json: field 'pacing' = 3; expected 'lockstep' or 'realtime'"),
    ('{"pacing": "fast"}', r"field 'pacing' = 'fast'"),
    ('{"speed": 2}', r"run.json: unknown fields 'speed'"),
    ('[1, 2]', r"run.json: is an array"),
    ('{"scenario": ', r"run.json: not valid JSON: line 1, column 14"),
    ('[' * 100_000, r"run.json: not valid JSON"),
    ('{"timeout_s": Infinity}', r"field 'timeout_s' = inf; expected a number of seconds in \(0, 86400\]"),
    ('{"period_s": true}', r"field 'period_s' = True"),
    ('{"hold_forever": "yes"}', r"field 'hold_forever' = 'yes'; expected true or false"),
    ('{"gains": 5}', r"field 'gains' = 5; expected null or a path"),
    ('{"scenario": {"duration_s": 1e12}}', r"field 'scenario': duration_s = 1000000000000.0"),
    ('{"scenario": {"seed": -3}}', r"field 'scenario': seed = -3"),
    ('{"period_s": 0.0001, "scenario": {"duration_s": 600}}', r"6000000 cycles .* at most 600000"),
    ('{"bus": {"interface": "pcan", "robot": {"channel": "a"}, "plant": {"channel": "b"}}}',
     r"field 'bus': interface = 'pcan'"),
    ('{"bus": {"interface": "virtual", "robot": {"channel": "a", "port": 70000}, "plant": {"channel": "b"}}}',
     r"field 'bus': robot.port = 70000"),
    ('{"derived": 5}', r"field 'derived' = 5; expected null or the object"),
    ('{"derived": {"joints": [], "plant_substeps": 3}}', r"field 'derived': joints is an array; expected 7"),
])
def test_bad_run_configuration_is_a_config_error_naming_the_field(text, match):
    with pytest.raises(ConfigError, match=match):
        RunConfig.from_json(text, "run.json")


def test_run_configuration_in_binary_is_refused():
    with pytest.raises(ConfigError, match=r"run.json: not UTF-8 text \(byte 0xff at offset 0\)"):
        RunConfig.from_json(b"\xff\xfe{}", "run.json")


def test_derived_joint_configuration_is_type_checked():
    doc = json.loads(RunConfig(derived=PreparedNodes.from_doc(derived_doc())).to_json())
    assert RunConfig.from_json(json.dumps(doc)).derived.to_doc() == doc["derived"]
    doc["derived"]["joints"][2]["stiffness_nm_per_rad"] = "stiff"
    with pytest.raises(ConfigError, match=r"field 'derived': joints\[2\].stiffness_nm_per_rad = 'stiff'"):
        RunConfig.from_json(json.dumps(doc), "run.json")
    doc = json.loads(RunConfig(derived=PreparedNodes.from_doc(derived_doc())).to_json())
    doc["derived"]["joints"][2]["period_s"] = 2.5e-4
    with pytest.raises(ConfigError, match=r"joints\[2\].period_s = 0.00025 but the run's period_s"):
        RunConfig.from_json(json.dumps(doc), "run.json")


def test_run_configuration_members_are_typed():
    """A mapping where an object belongs is refused by name, not run half-parsed."""
    with pytest.raises(ConfigError, match=r"run configuration: scenario is dict; expected a "
                                          r"Scenario"):
        RunConfig(scenario={"duration_s": 1.0})
    with pytest.raises(ConfigError, match=r"run configuration: bus is dict; expected a BusConfig"):
        RunConfig(bus=bus_config("virtual").to_dict())
    with pytest.raises(ConfigError, match=r"derived is dict; expected None or PreparedNodes"):
        RunConfig(derived=derived_doc())


@settings(max_examples=200, deadline=None, database=None)
@given(initial=st.lists(st.floats(-2.9, 2.9), min_size=7, max_size=7),
       target=st.floats(-2.9, 2.9))
def test_a_scenario_reaches_other_processes_bit_for_bit(initial, target):
    """What a node process reads back from the JSON is the scenario this process runs, to
    the last bit, for angles in radians that no decimal degree maps to exactly."""
    from robot_controller import Move
    scenario = replace(default_scenario(7), initial_q2_rad=initial,
                       moves=[Move("quintic", (2,), (target,), 0.1, 1.0)])
    cfg = RunConfig(scenario=scenario)
    again = RunConfig.from_json(cfg.to_json())
    assert again.scenario == cfg.scenario and again == cfg
    assert RunConfig.from_json(again.to_json()).to_json() == cfg.to_json()
    # the stored angles are where the given ones parse back to: within one ulp
    for given_rad, stored_rad in zip(initial, cfg.scenario.initial_q2_rad):
        assert abs(stored_rad - given_rad) <= math.ulp(given_rad)


def derived_doc() -> dict:
    joints = [JointNodeConfig(axis=a, stiffness_nm_per_rad=14000.0, motor_torque_rating_nm=176.0,
                              position_limits_rad=(-2.0, 2.0)).to_dict() for a in range(1, 8)]
    return {"joints": joints, "plant_substeps": 3}


# ---- URDFs -------------------------------------------------------------------------------
LINK1_MASS = '<mass value="3.022361"/>'


@pytest.mark.parametrize("old, new, match", [
    (LINK1_MASS, '<mass value="nan"/>', r"link 'link1' <mass value> = 'nan'; expected a finite"),
    (LINK1_MASS, '<mass value="inf"/>', r"link 'link1' <mass value> = 'inf'"),
    (LINK1_MASS, '<mass value="-1"/>', r"link 'link1' <mass value> = '-1'; expected a mass > 0"),
    (LINK1_MASS, '<mass value="0"/>', r"link 'link1' <mass value> = '0'; expected a mass > 0 \(the link moves\)"),
    (LINK1_MASS, '<mass value="1e300"/>', r"link 'link1' <mass value> = '1e300'.*at most 100000 kg"),
    ('ixx="0.022575"', 'ixx="nan"', r"link 'link1' <inertia ixx> = 'nan'"),
    ('ixx="0.022575"', 'ixx="-0.1"', r"link 'link1' <inertia .*>: not positive semi-definite"),
    ('ixx="0.022575" ixy="0"', 'ixx="0.022575" ixy="1"', r"link 'link1' <inertia .*>: not positive semi-definite"),
    ('ixx="0.022575" ixy="0" ixz="0" iyy="0.022575"', 'ixx="0.0001" ixy="0" ixz="0" iyy="0.0001"',
     r"link 'link1' <inertia .*>: principal moments .* break the triangle inequality"),
    ('<origin xyz="0 0 -0.080000"', '<origin xyz="0 nan -0.080000"', r"link 'link1' <inertial> <origin xyz> = '0 nan"),
    ('<origin xyz="0 0 0.110000"', '<origin xyz="0 0 1e400"', r"joint 'a1' <origin xyz> = '0 0 1e400'"),
    ('<axis xyz="0 0 1"/>', '<axis xyz="0 0 0"/>', r"joint 'a1' <axis xyz> = '0 0 0'; expected a non-zero"),
    ('<axis xyz="0 0 1"/>', '<axis xyz="0 inf 1"/>', r"joint 'a1' <axis xyz> = '0 inf 1'"),
    ('lower="-2.967060"', 'lower="nan"', r"joint 'a1' <limit lower> = 'nan'"),
    ('lower="-2.967060" upper="2.967060"', 'lower="2.967060" upper="-2.967060"', r"joint 'a1' <limit .*>: expected lower <= upper"),
    ('effort="176.0"', 'effort="-176.0"', r"joint 'a1' <limit effort> = '-176.0'"),
    ("<robot name=\"lwr7\">", "<robot name=\"lwr7\"><link name='x'>", r"not well-formed XML"),
])
def test_urdf_with_impossible_numbers_is_refused_naming_link_and_attribute(old, new, match, tmp_path):
    text = URDF.read_text()
    assert old in text
    path = tmp_path / "arm.urdf"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(RobotModelError, match=match) as err:
        RobotModel.from_files(path, DRIVES)
    assert str(err.value).startswith(str(path))


def test_urdf_parser_errors_refuse_the_file_on_one_line(tmp_path, capfd):
    """What the XML check leaves to urdfdom (a visual's geometry) is refused with its message."""
    text = URDF.read_text().replace(
        "</inertial>\n  </link>\n  <link name=\"link2\">",
        "</inertial>\n    <visual><geometry><box size=\"1 x 1\"/></geometry></visual>\n"
        "  </link>\n  <link name=\"link2\">", 1)
    path = tmp_path / "arm.urdf"
    path.write_text(text)
    with pytest.raises(RobotModelError, match=r"the URDF parser reports: .*\[x\]"):
        RobotModel.from_files(path, DRIVES)
    assert capfd.readouterr().err == ""        # nothing of urdfdom's reached the terminal


def test_binary_urdf_is_refused(tmp_path):
    path = tmp_path / "arm.urdf"
    path.write_bytes(bytes(range(128, 256)))
    with pytest.raises(RobotModelError, match=r"not UTF-8 text \(byte 0x80 at offset 0\)"):
        RobotModel.from_files(path, DRIVES)


# ---- hypothesis: mutate valid documents of every schema ---------------------------------------
TEXT = st.text(st.characters(blacklist_categories=("Cs",)), max_size=12)
LEAF = st.one_of(
    st.none(), st.booleans(), st.integers(), TEXT,
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 1, 7, 2**64, -(2**63), 10**30, 0.0, -0.0, 1e300, -1e300, 1e-300,
                     1e-3, 600.0, 600.001, math.inf, -math.inf, math.nan, "", "1e3", "fixed",
                     "step", "virtual", "a1", "lockstep"]),
)
VALUE = st.recursive(LEAF, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                   st.dictionaries(TEXT, inner, max_size=4)),
                     max_leaves=8)


def _paths(doc, prefix=()):
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, prefix + (i,))


@st.composite
def mutated(draw, base, keys=()):
    """``base`` with 1..3 of: a value anywhere replaced, a key or item deleted, one added."""
    doc = copy.deepcopy(base)
    if draw(st.integers(0, 19)) == 0:
        return draw(VALUE)                      # not even the right kind of document
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(doc) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        op = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        parent = doc
        for step in path[:-1]:
            parent = parent[step]
        last = path[-1]
        if op == "replace":
            parent[last] = draw(VALUE)
        elif op == "delete":
            del parent[last]
        elif isinstance(parent[last], dict):
            parent[last][draw(st.one_of(TEXT, st.sampled_from(list(keys) or ["x"])))] = draw(VALUE)
        elif isinstance(parent[last], list):
            parent[last].append(draw(VALUE))
    return doc


def _load(text_or_doc, load):
    """Run ``load``; the only exceptions allowed are the ones cli.py turns into exit 2."""
    try:
        return load(text_or_doc)
    except EXPECTED_ERRORS:
        return None


def _yaml_text(doc) -> str:
    try:
        return dump_yaml(doc)
    except ValueError:          # an int too long for str(): PyYAML cannot write it
        return ""


FUZZ = settings(max_examples=120, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

SCENARIO = default_scenario(7).to_doc()
SCENARIO["moves"].append({"kind": "step", "axes": [7], "target_deg": 10, "start_s": 2.0})
SCENARIO["gain_changes"] = [{"at_s": 1.0, "axis": 2, "kp_nm_per_rad": 5000.0,
                             "kd_nms_per_rad": 350.0, "kt_nm_per_rad": 5000.0,
                             "ks_nms_per_rad": 300.0}]
SCENARIO_KEYS = ["initial_q2_deg", "moves", "duration_s", "variant", "seed", "kind", "axes",
                 "target_deg", "start_s", "at_s", "axis"]


@FUZZ
@given(doc=mutated(SCENARIO, SCENARIO_KEYS))
def test_fuzzed_scenario_loads_or_is_refused(model, doc):
    def load(d):
        scenario = parse_scenario(d, 7, "s.yaml")
        trajectory = scenario.trajectory(model)
        return scenario, trajectory
    for loaded in (_load(doc, load), _load(_yaml_text(doc), lambda t: load(parse_yaml(t, "scenario", "s.yaml")))):
        if loaded is not None:
            scenario, trajectory = loaded
            assert isinstance(scenario, Scenario)
            assert 1e-3 <= scenario.duration_s <= MAX_DURATION_S
            assert isinstance(scenario.seed, int) and scenario.seed >= 0
            assert all(math.isfinite(x) for x in trajectory.sample(scenario.duration_s))


@FUZZ
@given(doc=mutated(drives_doc(), ["joints", "stiffness_nm_per_rad", "name", "position_limits_rad"]))
def test_fuzzed_drive_file_loads_or_is_refused(model, doc):
    def load(text):
        return model.with_drives(parse_drives_yaml(text, "d.yaml", model.joint_names))
    loaded = _load(_yaml_text(doc), load)
    if loaded is not None:
        for d in loaded.drives:
            assert 1e-6 <= d.motor_inertia_kgm2 <= 1e4 and 1 <= d.stiffness_nm_per_rad <= 1e8


@FUZZ
@given(doc=mutated(gains_doc(), ["axes", "period_s", "version", "name", "bandwidth_hz"]))
def test_fuzzed_gains_file_loads_or_is_refused(model, doc):
    # structure, types and period only: validating seven axes per example would take minutes
    loaded = _load(_yaml_text(doc), lambda t: parse_gains_file(
        parse_yaml(t, "gains file", "g.yaml"), model, "g.yaml", validate=False))
    if loaded is not None:
        assert len(loaded.gains) == 7 and loaded.period_s == 1e-3


@settings(max_examples=12, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(values=st.lists(st.one_of(LEAF, st.floats(-1e13, 1e13)), min_size=4, max_size=4))
def test_fuzzed_gains_reach_the_validation_and_are_refused_cleanly(model, values):
    """Arbitrary gains on axis 1 through the stability conditions (axis 2 stops the load)."""
    doc = gains_doc()
    doc["axes"][0].update(zip(GAIN_KEYS, values))
    doc["axes"][1]["kp_nm_per_rad"] = "stop here"
    with pytest.raises(ConfigError):
        parse_gains_file(doc, model, "g.yaml")


RUN_CONFIG = json.loads(RunConfig().to_json())
PREPARED = json.loads(RunConfig(derived=PreparedNodes.from_doc(derived_doc())).to_json())


@FUZZ
@given(doc=st.one_of(mutated(RUN_CONFIG, list(RUN_CONFIG)), mutated(PREPARED, ["joints"])))
def test_fuzzed_run_configuration_loads_or_is_refused(doc):
    try:
        text = json.dumps(doc)
    except ValueError:          # an int too long for str()
        assume(False)
    loaded = _load(text, RunConfig.from_json)
    if loaded is not None:
        assert loaded.n_cycles >= 1 and loaded.bus is not None
        assert RunConfig.from_json(loaded.to_json()) == loaded


# ---- end to end: one line, exit 2, the field named -------------------------------------------
def robot_emu(*args):
    return subprocess.run([sys.executable, "-m", "robot_emu", *args], capture_output=True,
                          text=True, timeout=300, cwd=ROOT)


def _write(tmp_path, name, content):
    path = tmp_path / name
    (path.write_bytes if isinstance(content, bytes) else path.write_text)(content)
    return str(path)


E2E = [
    ("scenario moves: 5", lambda t: ["simulate", "--config", _write(t, "s.yaml", "moves: 5\n")], "moves"),
    ("scenario seed: -3", lambda t: ["simulate", "--config", _write(t, "s.yaml", "seed: -3\n")], "seed"),
    ("scenario duration 1e12", lambda t: ["simulate", "--config", _write(t, "s.yaml", "duration_s: 1.0e+12\n")],
     "duration_s"),
    ("binary scenario", lambda t: ["simulate", "--config", _write(t, "s.yaml", b"\xc0\x00\xff" * 50)],
     "not UTF-8"),
    ("--duration-s inf", lambda t: ["simulate", "--duration-s", "inf"], "--duration-s"),
    ("drives stiffness 1e300", lambda t: ["simulate", "--urdf", str(URDF), "--drives", _write(
        t, "d.yaml", DRIVES.read_text().replace("stiffness_nm_per_rad: 14000.0",
                                                "stiffness_nm_per_rad: 1e300", 1))],
     "stiffness_nm_per_rad"),
    ("gains at 0.25 ms", lambda t: ["simulate", "--gains", _write(t, "g.yaml", dump_yaml(fast_gains_doc(2.5e-4)))],
     "period_s"),
    ("URDF mass nan", lambda t: ["simulate", "--drives", str(DRIVES), "--urdf", _write(
        t, "a.urdf", URDF.read_text().replace(LINK1_MASS, '<mass value="nan"/>', 1))], "mass"),
    ("run config scenario 5", lambda t: ["launch", "--run-config", _write(t, "r.json", '{"scenario": 5}')],
     "scenario"),
    ("node, binary run config", lambda t: ["node", "joint-3", "--run-config",
                                           _write(t, "r.json", b"\xc0\x00\xff" * 50)], "not UTF-8"),
    ("node, run config scenario 5", lambda t: ["node", "plant", "--run-config",
                                               _write(t, "r.json", '{"scenario": 5}')], "scenario"),
]


@pytest.mark.parametrize("label, argv, field", E2E, ids=[e[0] for e in E2E])
def test_bad_input_end_to_end_is_one_error_line_and_exit_2(label, argv, field, tmp_path):
    result = robot_emu(*argv(tmp_path))
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    assert len(lines) == 1 and lines[0].startswith("error: ") and field in lines[0], result.stderr
