"""`robot-emu simulate` and `robot-emu gains` as a user runs them, the shipped
default gains, and clean errors for bad input."""
import subprocess
import sys

import numpy as np
import pytest
import yaml

from robot_controller import Move, Trajectory
from robot_emu.cli import COMMANDS, main
from robot_emu.closed_loop import TRACE_SIGNALS, Trace
from robot_emu.commands.gains import DEFAULT_BANDWIDTH_HZ, design_axis
from robot_emu.config import ConfigError, load_gains, parse_gains_file
from robot_model import RobotModel
from robot_model.yaml_loader import load_yaml


@pytest.fixture(scope="module")
def model():
    return RobotModel.default()


def robot_emu(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "robot_emu", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_simulate_step_writes_trace_plot_and_summary(tmp_path):
    out = tmp_path / "run"
    result = robot_emu("simulate", "--axes", "2", "--step-deg", "0.1", "--duration-s", "1.0",
                       "--out", str(out), "--quiet")
    assert result.returncode == 0, result.stderr
    trace = Trace.load(out / "trace.npz")
    assert trace.n_cycles == 1000 and set(TRACE_SIGNALS) <= set(trace.signals)
    q2, q2d = trace["q2_rad"], trace["q2d_rad"]
    step = np.radians(0.1)
    assert q2d[-1, 1] - q2d[0, 1] == pytest.approx(step)          # the step was commanded
    assert abs(q2[-1, 1] - q2d[-1, 1]) < 0.05 * step               # and followed
    png = (out / "plot.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    summary = (out / "summary.txt").read_text()
    assert "overshoot_%" in summary and "real-time factor" in summary
    axis2 = [line for line in summary.splitlines() if line.split()[:1] == ["2"]][0].split()
    assert float(axis2[1]) == pytest.approx(step, abs=1e-4)


def test_simulate_csv_trace_reads_back(tmp_path):
    result = robot_emu("simulate", "--axes", "7", "--move-deg", "2", "--move-duration-s", "0.2",
                       "--duration-s", "0.5", "--trace-format", "csv", "--variant", "float",
                       "--out", str(tmp_path), "--quiet")
    assert result.returncode == 0, result.stderr
    data = np.genfromtxt(tmp_path / "trace.csv", delimiter=",", names=True)
    assert data.shape == (500,)
    assert data["q2d_rad7"][-1] - data["q2d_rad7"][0] == pytest.approx(np.radians(2.0))


@pytest.mark.parametrize("args,message", [
    (["simulate", "--axes", "9", "--step-deg", "1"], "axis 9 does not exist; axes are numbered 1..7"),
    (["simulate", "--step-deg", "1"], "need --axes"),
    (["simulate", "--axes", "2", "--move-deg", "500"], "axis 2 set-point .* outside its limits"),
    (["simulate", "--duration-s", "-1"], r"--duration-s -1.0: must be a number of seconds from 0.001"),
    (["simulate", "--config", "/nonexistent.yaml"], "cannot read scenario /nonexistent.yaml"),
    (["gains", "--axis", "8"], "--axis 8: axes are numbered 1..7"),
    (["simulate", "--urdf", "x.urdf"], "--urdf and --drives go together"),
])
def test_bad_input_gives_one_clean_error_line(args, message, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")
    import re
    assert re.search(message, err[0]), err[0]


def test_broken_scenario_file_names_the_entry(tmp_path, capsys):
    bad = tmp_path / "s.yaml"
    bad.write_text("moves:\n  - {kind: wiggle, axes: [2], target_deg: 10, duration_s: 1}\n")
    assert main(["simulate", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "moves[0]" in err and "wiggle" in err and "step" in err
    bad.write_text("moves: [\n")
    assert main(["simulate", "--config", str(bad)]) == 2
    assert "is not valid YAML" in capsys.readouterr().err


def test_gains_file_with_unstable_or_broken_gains_is_refused(model, tmp_path, capsys):
    doc = load_yaml(load_gains(None, model).to_yaml(model))
    doc["axes"][1]["kt_nm_per_rad"] = -2e4                           # k + kT < 0
    with pytest.raises(ConfigError, match=r"axes\[1\] \(a2\).*\(24\)"):
        parse_gains_file(doc, model, "test")
    doc = load_yaml(load_gains(None, model).to_yaml(model))
    doc["axes"][3]["kd_nms_per_rad"] = -3000.0                       # destabilizes
    with pytest.raises(ConfigError, match=r"axes\[3\] \(a4\).*unstable"):
        parse_gains_file(doc, model, "test")
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(doc))
    assert main(["simulate", "--gains", str(path)]) == 2
    assert "a4" in capsys.readouterr().err
    # strict passivity: the shipped robust gains break (36) on axis 1 and are refused
    with pytest.raises(ConfigError, match=r"\(36\)"):
        load_gains(None, model, strict_passivity=True)


def test_shipped_default_gains_are_what_the_gains_command_designs(model):
    """The robust design is deterministic for given numpy/scipy/Pinocchio versions; across
    versions its optimizer may stop a little elsewhere (seen: 0.5 % in K_P).  The shipped
    gains must stay what the design asks for: its bandwidth, and damping as good as a
    fresh design's, with gains within 2 % of it."""
    from joint_dsp.gains import bandwidth_hz, worst_damping_ratio
    from robot_emu.commands.gains import joint_plant_linear
    shipped = load_gains(None, model)
    assert shipped.design == "robust" and shipped.bandwidth_hz == DEFAULT_BANDWIDTH_HZ
    for axis in (0, 6):  # two axes keep this quick
        fresh = design_axis(model, axis, "robust", DEFAULT_BANDWIDTH_HZ[axis])
        plant = joint_plant_linear(model, axis)
        m_lo, m_hi = plant.link_inertia_min_kgm2, plant.link_inertia_max_kgm2
        ship = shipped.gains[axis]
        assert bandwidth_hz(plant, ship, m_hi) == pytest.approx(DEFAULT_BANDWIDTH_HZ[axis], rel=0.01)
        inertias = np.geomspace(m_lo, m_hi, 9)
        worst = min(worst_damping_ratio(plant, ship, m) for m in inertias)
        worst_fresh = min(worst_damping_ratio(plant, fresh, m) for m in inertias)
        assert worst >= worst_fresh - 0.01, (axis, worst, worst_fresh)
        assert np.allclose(ship.as_tuple(), fresh.as_tuple(), rtol=0.02), (axis, ship, fresh)


def test_gains_command_prints_gains_poles_and_margins(tmp_path):
    result = robot_emu("gains", "--axis", "2", "--design", "placement", "--bandwidth-hz", "3")
    assert result.returncode == 0, result.stderr
    out = result.stdout
    for text in ("K_P =", "K_T =", "closed-loop poles", "(24)", "(27)", "(36)",
                 "linear-stability", "globally stable proven"):
        assert text in out
    # the four-gain placement breaks the passivity condition (36), as the paper's remark implies
    assert "(36)" in out and "FAIL" in out.split("(36)")[1].splitlines()[0]
    strict = robot_emu("gains", "--axis", "2", "--design", "placement", "--bandwidth-hz", "3",
                       "--strict-passivity")
    assert strict.returncode == 2 and "REFUSED" in strict.stdout and "(36)" in strict.stdout


def test_default_gains_keep_the_coupled_arm_well_behaved(model):
    """The per-joint design ignores inertial coupling (eq. 5's bold terms): check
    the whole 7-axis arm with the shipped gains on a small step of every axis."""
    from plant import FlexibleJointPlant, SensorModel
    from robot_emu.closed_loop import ClosedLoop
    q0 = np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 45.0, 0.0])
    target = tuple(q0 + 0.005)
    traj = Trajectory(q0, [Move("step", tuple(range(7)), target, 0.1)])
    plant = FlexibleJointPlant(model, friction=False, sensor_model=SensorModel(model, quantize=False))
    plant.reset(q0)
    trace = ClosedLoop(model, plant, list(load_gains(None, model).gains), traj,
                       variant="float").run(2.0)
    err = np.abs(trace["q2d_rad"] - trace["q2_rad"])
    assert np.max(err[-200:]) < 1e-4                  # every axis settled on its target
    assert np.max(err[200:]) < 0.006                  # no axis ran away meanwhile (step 5 mrad)


@pytest.mark.parametrize("command", [c.__name__.rsplit(".", 1)[1] for c in COMMANDS])
def test_help_shows_each_default_once(command, capsys):
    import re
    with pytest.raises(SystemExit):
        main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: None)" not in text and "(default: False)" not in text
    # an option whose help already states its default gets no second one
    assert not re.search(r"default[^()]*\)\s*\(default: ", text), text


@pytest.mark.parametrize("argv, message", [
    (["convert", "a.mcap", "b.log", "--ids", "0x80,zz"],
     "robot-emu convert: argument --ids: CAN ID list '0x80,zz': 'zz' is not an identifier"),
    (["replay", "a.mcap", "--nodes", "joint-9"],
     "robot-emu replay: argument --nodes: node list 'joint-9': 'joint-9' is not a node"),
    (["simulate", "--duration-s", "soon"], "robot-emu simulate: argument --duration-s: invalid"),
    (["launch", "--no-such-flag"], "unrecognized arguments: --no-such-flag"),
])
def test_a_refused_command_line_is_one_error_line(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and message in err, err
    assert "--help)" in err
