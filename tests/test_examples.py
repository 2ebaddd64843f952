"""examples/: a robot controller written from docs/protocol.md alone, in plain python-can.
It passes the controller conformance suite and drives the emulated robot."""
from __future__ import annotations

import ast
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import random_udp_port
from robot_emu.cli import main

ROOT = Path(__file__).resolve().parents[1]
CONTROLLER = ROOT / "examples" / "minimal_controller.py"


def test_the_minimal_controller_uses_nothing_of_the_project():
    tree = ast.parse(CONTROLLER.read_text())
    imported = {(n.module if isinstance(n, ast.ImportFrom) else a.name).split(".")[0]
                for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))
                for a in (n.names if isinstance(n, ast.Import) else [n])}
    assert imported <= {"__future__", "argparse", "math", "struct", "sys", "time", "pathlib",
                        "can", "yaml"}, imported


def test_the_minimal_controller_passes_the_controller_conformance_suite(tmp_path, capsys):
    port = random_udp_port()
    master = subprocess.Popen([sys.executable, str(CONTROLLER), "--port", str(port)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        code = main(["conformance", "robot-controller", "--interface", "udp_multicast",
                     "--port", str(port), "--json", str(tmp_path / "c.json")])
    finally:
        _out, err = master.communicate(timeout=120)
    assert code == 0, capsys.readouterr().out
    assert master.returncode == 3 and "joint 4 did not answer" in err   # the silent joint


def test_the_minimal_controller_drives_the_emulated_robot(tmp_path):
    port = random_udp_port()
    out = tmp_path / "run"
    launch = subprocess.Popen([sys.executable, "-m", "robot_emu", "launch", "--without",
                               "robot-controller", "--port", str(port), "--out", str(out)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    master = subprocess.run([sys.executable, str(CONTROLLER), "--port", str(port),
                             "--move-deg", "3", "--duration-s", "0.5"],
                            capture_output=True, text=True, timeout=240)
    stdout, stderr = launch.communicate(timeout=120)
    assert master.returncode == 0, master.stderr
    assert launch.returncode == 0, stderr[-3000:]
    rows = {line.split()[0]: line.split() for line in stdout.splitlines() if line.strip()}
    assert all(rows[f"joint-{a}"][1:3] == ["0", "500"] for a in range(1, 8))
    with np.load(out / "nodes" / "plant.npz") as f:
        q2 = f["q2_rad"]
    assert math.degrees(q2[-1, 0] - q2[0, 0]) == pytest.approx(3.0, abs=0.2)
