"""The real-time runtime a node asks for (robot_bus.realtime): priorities in the
documented order, every step granted or refused in one note, undone on the way
out; the launcher's summary of what each node got."""
import json
import subprocess
import sys
from pathlib import Path

from robot_bus.realtime import NODE_PRIORITIES, node_priority

ROOT = Path(__file__).resolve().parents[1]


def test_the_controller_runs_above_the_plant_above_the_joints():
    controller, plant = node_priority("robot-controller"), node_priority("plant")
    joints = {node_priority(f"joint-{a}") for a in range(1, 8)}
    assert len(joints) == 1
    assert controller > plant > joints.pop() >= 1
    assert max(NODE_PRIORITIES.values()) < 50      # below the kernel's threaded IRQs


CHILD = r"""
import gc, json, os
from robot_bus.realtime import freeze_gc, realtime_setup
before = (os.sched_getscheduler(0), os.sched_getaffinity(0))
notes, undo = realtime_setup(priority=1, cpu=sorted(os.sched_getaffinity(0))[0], lock_memory=True)
during = os.sched_getscheduler(0)
notes.append(freeze_gc())
gc_off = not gc.isenabled()
undo()
after = (os.sched_getscheduler(0), os.sched_getaffinity(0))
print(json.dumps({"notes": notes, "fifo": during == os.SCHED_FIFO, "gc_off": gc_off,
                  "restored": before == after}))
"""


def test_each_step_is_granted_or_refused_in_one_note_and_undone():
    r = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True,
                       cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    notes = out["notes"]
    assert len(notes) == 5, notes         # slack, CPU, FIFO, memory, gc
    assert notes[0].startswith(("timer slack 1 ns", "timer slack unchanged"))
    assert notes[1].startswith(("pinned to CPU", "not pinned to CPU"))
    assert notes[2] == "SCHED_FIFO priority 1" if out["fifo"] else \
        notes[2].startswith("no SCHED_FIFO priority 1 (")
    assert notes[3] == "memory locked" or notes[3].startswith("memory not locked (")
    assert notes[4] == "gc frozen after start-up" and out["gc_off"]
    assert out["restored"]


def test_the_launcher_prints_one_line_per_distinct_grant():
    from robot_emu.commands.launch import runtime_lines
    granted = ["timer slack 1 ns (was 50000 ns)", "SCHED_FIFO priority 40", "memory locked"]
    reports = {f"joint-{a}": {"runtime": granted} for a in range(1, 8)}
    reports["plant"] = {"runtime": ["timer slack 1 ns (was 50000 ns)",
                                    "no SCHED_FIFO priority 35 ([Errno 1] Operation not "
                                    "permitted); runs at normal priority"]}
    reports["robot-controller"] = {"runtime": []}          # lockstep: nothing asked
    lines = runtime_lines(reports)
    assert lines == [
        "real time: plant: timer slack 1 ns (was 50000 ns), no SCHED_FIFO priority 35 "
        "([Errno 1] Operation not permitted); runs at normal priority",
        "real time: joint-1..7: timer slack 1 ns (was 50000 ns), SCHED_FIFO priority 40, "
        "memory locked"]


def test_the_architecture_doc_states_the_runtime_as_the_code_does():
    """docs/architecture.md's table of who wakes when repeats the constants: they agree."""
    from plant.node import PlantNodeConfig
    from robot_bus.node import ARMING_CYCLES, IN_STEP_CYCLES
    from robot_bus.realtime import SYNC_SPIN_S
    text = (ROOT / "docs" / "architecture.md").read_text()
    rows = {line.split("|")[1].strip(): line for line in text.splitlines()
            if line.startswith("| ") and line.count("|") == 5}
    assert f"| {node_priority('robot-controller')} |" in rows["robot controller"]
    assert f"| {node_priority('plant')} |" in rows["plant"]
    assert f"| {node_priority('joint-1')} |" in rows["joint DSP"]
    assert f"spinning its last {SYNC_SPIN_S * 1e6:.0f} µs" in rows["robot controller"]
    assert f"{PlantNodeConfig().torque_gather_s * 1e3:g} ms after its SENSORS" in rows["plant"]
    assert (f"kept the cycle {IN_STEP_CYCLES} times\nin a row, or from cycle {ARMING_CYCLES} on"
            in text)
    protocol = " ".join((ROOT / "docs" / "protocol.md").read_text().split())
    assert f"{IN_STEP_CYCLES} times in a row (`IN_STEP_CYCLES`)" in protocol
    assert f"from cycle {ARMING_CYCLES} on (`ARMING_CYCLES`)" in protocol
