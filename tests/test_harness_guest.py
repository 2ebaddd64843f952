"""The harness on real SocketCAN, in a QEMU guest (tests/guest/harness_scenario.py).

A foreign joint: examples/c_joint, a C program written from docs/protocol.md that
links the shipped kernel, as joint-3.  It must pass the conformance suite bit for
bit against the reference kernel, and a move of every axis with `robot-emu test
--external joint-3` must give the very numbers of the in-process run with it in
joint-3's place.  The C program is built here, on the host, by its Makefile with
-Werror, and the guest runs that binary.

In the same run, error frames, the fault only SocketCAN has: sent onto both buses
mid-move, every node of the project counts them and the run is the one without
them.  One short move holds both (a lockstep cycle costs some 200 ms under TCG).

In CI this runs (conftest.require fails instead of skipping).
"""
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import require

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "c_joint"
SCENARIO_TIMEOUT_MS = 30000          # the TCG guest runs Python some 50x slower


def build(tmp_path: Path) -> Path:
    require(shutil.which("make") is not None and (shutil.which("cc") or shutil.which("gcc")),
            "make and a C compiler are needed to build examples/c_joint")
    work = tmp_path / "c_joint"
    shutil.copytree(EXAMPLE, work, ignore=shutil.ignore_patterns("c_joint"))
    r = subprocess.run(["make", "-C", str(work), f"KERNEL={ROOT / 'c_kernels'}"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    return work / "c_joint"


def board_configs(tmp_path: Path) -> tuple[Path, Path]:
    """The joint's config for the conformance bench, and for the scenario run (its
    longer timeout), from the run configuration the bench's own joint would run."""
    run_config = tmp_path / "j3.json"
    r = subprocess.run([sys.executable, "-m", "robot_emu", "conformance", "joint-3",
                        "--interface", "socketcan", "--write-run-config", str(run_config)],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    sys.path.insert(0, str(EXAMPLE))
    try:
        from board_config import board_config
    finally:
        sys.path.remove(str(EXAMPLE))
    doc = json.loads(run_config.read_text())
    conformance = tmp_path / "conformance.conf"
    conformance.write_text(board_config(doc, 3))
    for joint in doc["derived"]["joints"]:
        joint["timeout_s"] = SCENARIO_TIMEOUT_MS / 1e3
    scenario = tmp_path / "scenario.conf"
    scenario.write_text(board_config(doc, 3))
    return conformance, scenario


def load_guest_script():
    import importlib.util
    spec = importlib.util.spec_from_file_location("harness_scenario",
                                                  ROOT / "tests" / "guest" / "harness_scenario.py")
    guest = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(guest)
    return guest


def prepare_run(tmp_path: Path) -> Path:
    """The guest's `robot-emu test` run prepared here, with its own arguments."""
    path = tmp_path / "scenario.prepared"
    args = load_guest_script().scenario_args(str(SCENARIO_TIMEOUT_MS))
    r = subprocess.run([sys.executable, "-m", "robot_emu", "test", *args,
                        "--write-prepared", str(path)], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and path.exists(), r.stderr
    return path


@pytest.fixture(scope="module")
def guest_results(tmp_path_factory):
    from robot_emu import guest as vg
    ok, reason = vg.guest_available(prepare_if_missing=True)
    require(ok, reason)
    tmp = tmp_path_factory.mktemp("c_joint")
    binary = build(tmp)
    conformance, scenario = board_configs(tmp)
    prepared = prepare_run(tmp)
    out = tmp / "guest"
    t0 = time.monotonic()
    result = vg.run_in_guest([sys.executable, str(ROOT / "tests" / "guest" / "harness_scenario.py")],
                             timeout_s=1800, cwd=str(ROOT), keep_logs=out,
                             env={"GUEST_C_JOINT": str(binary),
                                  "GUEST_CONFORMANCE_CONF": str(conformance),
                                  "GUEST_SCENARIO_CONF": str(scenario),
                                  "GUEST_SCENARIO_TIMEOUT_MS": str(SCENARIO_TIMEOUT_MS),
                                  "GUEST_PREPARED": str(prepared)})
    print(f"guest run: {time.monotonic() - t0:.0f} s (boot {result.boot_s:.1f} s)")
    assert result.returncode == 0, result.stderr[-3000:]
    return out


def test_the_c_joint_passes_the_conformance_suite_bit_for_bit(guest_results):
    from junitparser import JUnitXml
    said = (guest_results / "conformance.stdout").read_text()
    joint_log = (guest_results / "c_joint.conformance.stderr").read_text()
    assert (guest_results / "conformance.exit").read_text() == "0", said + joint_log
    checks = json.loads((guest_results / "conformance.json").read_text())["checks"]
    assert len(checks) >= 20 and all(c["passed"] for c in checks), checks
    assert any("within 0 N m" in c["name"] for c in checks)     # tau_m bit for bit
    suite = next(iter(JUnitXml.fromfile(str(guest_results / "conformance.xml"))))
    assert all(case.is_passed for case in suite) and len(list(suite)) == len(checks)


def scenario_record(guest_results: Path) -> dict:
    said = (guest_results / "scenario.stdout").read_text()
    logs = "".join(f"\n--- {log.name}\n" + log.read_text()[-1500:]   # kept only on failure
                   for log in sorted(guest_results.glob("scenario.*.log")))
    joint_log = (guest_results / "c_joint.scenario.stderr").read_text()
    assert (guest_results / "scenario.exit").read_text() == "0", said[-4000:] + joint_log + logs
    assert "waiting for joint-3 (node 0x03, not started here)" in said
    return json.loads((guest_results / "scenario.record.json").read_text())


def test_a_move_with_the_c_joint_as_joint_3_is_the_in_process_run_number_for_number(guest_results):
    record = scenario_record(guest_results)
    assert record["passed"] and record["run_config"]["bus"]["interface"] == "socketcan"
    assert record["final_states"]["joint-3"] == "OPERATIONAL"
    # lockstep is bit for bit the in-process run of the project's own nine nodes, the
    # same file without its bus and faults: with the C joint in joint-3's place every
    # measurement (tracking error and motor torque of all seven axes) is the same number
    import yaml
    from robot_emu.harness import run_spec
    from robot_emu.harness.spec import parse_spec_doc
    doc = yaml.safe_load(load_guest_script().SCENARIO.read_text())
    doc.pop("setup")
    doc.pop("faults")
    here = run_spec(parse_spec_doc(doc, "error_frames.yaml"))
    assert here.passed
    ours = {(m.criterion, m.subject): m.measured for m in here.measurements}
    theirs = {(m["criterion"], m["subject"]): m["measured"] for m in record["measurements"]}
    assert len([v for v in ours.values() if isinstance(v, float)]) == 14
    assert theirs == ours


def test_error_frames_on_both_buses_are_counted_by_every_python_node(guest_results):
    said = (guest_results / "scenario.stdout").read_text()
    assert "cycle 150: 20 error frames sent on the robot bus" in said
    assert "cycle 200: 20 error frames sent on the plant bus" in said
    record = scenario_record(guest_results)
    counted = {node: reasons.get("not a standard data frame", 0)
               for node, reasons in record["rejected_by_reason"].items()}
    # the eight nodes the harness started; the C joint's sockets have no error mask,
    # so its kernel drops them before they reach it, as on a board
    assert "joint-3" not in counted
    assert len(counted) == 8 and min(counted.values()) >= 20, counted
