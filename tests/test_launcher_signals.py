"""How runs end when somebody stops them: SIGTERM is a Ctrl-C for `launch`
(every node reports, exit 143), a lone `robot-emu node` says what it waits for
and stops cleanly, and the nodes' fault records reach the summary and the
capture."""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from conftest import processes_mentioning, random_udp_port

from robot_bus.capture.recorder import directory_attachments
from robot_bus.transport import bus_config, open_bus
from robot_emu.commands.launch import _clear_fault_dir, fault_record_lines
from robot_emu.wiring import NODE_NAMES

ROOT = Path(__file__).resolve().parents[1]
JOINTS = [n for n in NODE_NAMES if n.startswith("joint-")]






class Background:
    """A robot-emu command in the background; stdout and stderr read as they come."""

    def __init__(self, *args, **popen):
        self.proc = subprocess.Popen([sys.executable, "-m", "robot_emu", *map(str, args)],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     cwd=ROOT, **popen)
        self.out: list[str] = []
        self.err: list[str] = []
        self._threads = [threading.Thread(target=self._pump, args=(s, lines), daemon=True)
                         for s, lines in ((self.proc.stdout, self.out), (self.proc.stderr, self.err))]
        for t in self._threads:
            t.start()

    @staticmethod
    def _pump(stream, lines):
        for line in stream:
            lines.append(line)

    @property
    def stderr(self) -> str:
        return "".join(self.err)

    @property
    def stdout(self) -> str:
        return "".join(self.out)

    def wait_for(self, predicate, what: str, timeout_s: float = 180):
        deadline = time.monotonic() + timeout_s
        while not predicate():
            assert self.proc.poll() is None, f"exited {self.proc.returncode}:\n{self.stderr}"
            assert time.monotonic() < deadline, f"no {what}:\n{self.stderr}"
            time.sleep(0.05)

    def wait_for_cycles(self, at_least: int = 50, timeout_s: float = 180):
        def cycles():
            seen = [int(line.split()[1].split("/")[0]) for line in self.err
                    if line.startswith("cycle ")]
            return seen and seen[-1] >= at_least
        self.wait_for(cycles, f"progress to cycle {at_least}", timeout_s)

    def finish(self, timeout_s: float = 60) -> int:
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise
        for t in self._threads:
            t.join(timeout=10)
        return self.proc.returncode


def launch_hold(out: Path, *extra, **popen) -> Background:
    return Background("launch", "--interface", "udp_multicast", "--port", random_udp_port(), "--hold",
                      "--out", out, *extra, **popen)


def test_sigterm_stops_a_launch_like_ctrl_c_every_node_reports_and_it_exits_143(tmp_path):
    out = tmp_path / "run"
    run = launch_hold(out)
    try:
        run.wait_for_cycles()
        run.proc.send_signal(signal.SIGTERM)       # the launcher only, as a service manager does
        code = run.finish()
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
    assert code == 143, run.stderr
    assert "stopped by SIGTERM: every node stopped" in run.stderr
    assert run.stdout.startswith("node ") and all(n in run.stdout for n in NODE_NAMES), run.stdout
    reports = json.loads((out / "reports.json").read_text())
    assert set(reports) == set(NODE_NAMES), run.stderr
    assert all(r["cycles"] > 0 for r in reports.values())
    summary = (out / "summary.txt").read_text()
    assert all(n in summary for n in NODE_NAMES)
    assert processes_mentioning(str(out)) == []


def test_json_lines_into_a_pipe_nobody_reads_go_nowhere_instead_of_raising():
    from robot_emu.commands.node import json_lines
    r, w = os.pipe()
    os.close(r)                                  # the launcher is gone
    with os.fdopen(w, "w") as stream:
        write = json_lines(stream)
        write({"type": "progress", "cycle": 1})  # EPIPE, swallowed
        write({"type": "report"})
        stream.write("x" * 100_000)              # the descriptor now leads to /dev/null
        stream.flush()


def test_when_the_launcher_is_killed_every_node_still_stops(tmp_path):
    """SIGKILL leaves no report, but PR_SET_PDEATHSIG stops the nodes: even the controller,
    whose last progress line goes into a pipe nobody reads any more."""
    out = tmp_path / "run"
    run = launch_hold(out)
    try:
        run.wait_for_cycles()
        assert len(processes_mentioning(str(out))) == 10     # the launcher and nine nodes
        run.proc.kill()
        run.finish()
        deadline = time.monotonic() + 30
        while processes_mentioning(str(out)) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = processes_mentioning(str(out))
        assert left == [], [Path(f"/proc/{pid}/cmdline").read_bytes() for pid in left]
    finally:
        for pid in processes_mentioning(str(out)):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_lone_node_says_what_it_waits_for_and_a_signal_stops_it_with_a_report(sig):
    port = random_udp_port()
    node = Background("node", "joint-3", "--interface", "udp_multicast", "--port", port)
    try:
        node.wait_for(lambda: any("Ctrl-C stops it" in line for line in node.err),
                      "line saying what it waits for", timeout_s=120)
        time.sleep(0.3)                       # in its loop by now
        node.proc.send_signal(sig)
        code = node.finish()
    finally:
        if node.proc.poll() is None:
            node.proc.kill()
    said = [line for line in node.err if "Ctrl-C stops it" in line]
    assert len(said) == 1, node.stderr
    line = said[0]
    assert line.startswith("robot-emu node joint-3 on "), line
    assert f"robot bus (udp_multicast group 239.74.163.2 port {port})" in line, line
    assert f"plant bus (udp_multicast group 239.74.163.3 port {port + 1})" in line, line
    assert "NMT, COMMAND, SDO_REQUEST from robot-controller (robot bus)" in line, line
    assert "SENSORS from plant (plant bus)" in line, line
    assert code == 0, node.stderr
    report = json.loads(node.stdout)
    assert report["node"] == "joint-3" and report["type"] == "report", report
    assert report["exit_code"] == 0 and report["cycles"] == 0, report


# --- fault records --------------------------------------------------------------------

def test_launch_lists_each_fault_record_and_clears_those_of_an_earlier_run(tmp_path):
    out = tmp_path / "launch"
    faults = out / "faults"
    faults.mkdir(parents=True)
    (faults / "joint-2.csv").write_text("old\n")
    (faults / "notes.txt").write_text("kept\n")
    _clear_fault_dir(faults)
    assert sorted(p.name for p in faults.iterdir()) == ["notes.txt"]
    (faults / "joint-3.csv").write_text("t_ns\n1\n")
    reports = {"joint-3": {"fault_record": str((faults / "joint-3.csv").resolve()),
                           "failure": "sensors (plant) fell silent"},
               "joint-4": {"fault_record": None, "failure": None},
               "plant": {"fault_record": "/elsewhere/plant.csv", "failure": None}}
    assert fault_record_lines(reports, out) == [       # in NODE_NAMES order
        "fault record: /elsewhere/plant.csv (plant: no failure named)",
        f"fault record: {faults / 'joint-3.csv'} (joint-3: sensors (plant) fell silent)"]


def test_the_recorder_attaches_the_fault_records_of_its_attach_dir_when_it_stops(tmp_path):
    from mcap.reader import make_reader
    port = random_udp_port()
    faults = tmp_path / "faults"
    faults.mkdir()
    capture = tmp_path / "r.mcap"
    ready = tmp_path / "r.ready"
    rec = Background("record", capture, "--interface", "udp_multicast", "--port", port,
                     "--buses", "robot", "--ready-file", ready, "--json",
                     "--attach-dir", faults)
    bus = None
    try:
        rec.wait_for(ready.exists, "ready file", timeout_s=120)
        bus = open_bus(bus_config("udp_multicast", robot_port=port, environ={}).robot)
        for k in range(20):
            bus.send(can.Message(arbitration_id=0x080, data=k.to_bytes(4, "little"),
                                 is_extended_id=False, is_fd=True, bitrate_switch=True))
        # a node faults while the recording runs and writes its record
        record = b"# joint-3 fault: sensors (plant) fell silent\nt_ns,cycle\n1,2\n3,4\n"
        (faults / "joint-3.csv").write_bytes(record)
        (faults / "joint-3.txt").write_text("not a record")
        os.utime(faults / "joint-3.csv", ns=(1_700_000_000_123_456_789,) * 2)
        time.sleep(0.5)
        rec.proc.send_signal(signal.SIGINT)
        code = rec.finish()
    finally:
        if bus is not None:
            bus.shutdown()
        if rec.proc.poll() is None:
            rec.proc.kill()
    assert code == 0, rec.stderr
    report = json.loads(rec.out[-1])
    assert report["attached"] == ["fault_record/joint-3.csv"], report
    assert report["frames"] == {"robot_bus": 20}, report
    with capture.open("rb") as f:
        attachments = {a.name: a for a in make_reader(f).iter_attachments()}
    a = attachments["fault_record/joint-3.csv"]
    assert (a.media_type, a.data, a.log_time) == ("text/csv", record, 1_700_000_000_123_456_789)
    assert not any(n.endswith(".txt") for n in attachments), list(attachments)
    assert "attached fault_record/joint-3.csv" in rec.stderr
    assert directory_attachments(tmp_path / "missing") == []


# --- end to end; these depend on the nodes' side -------------------------------------

def test_ctrl_c_to_the_process_group_stops_every_joint_for_good(tmp_path):
    """What a terminal's Ctrl-C does: SIGINT to the launcher and all nine at once."""
    out = tmp_path / "run"
    run = launch_hold(out, start_new_session=True)
    try:
        run.wait_for_cycles(100)
        os.killpg(run.proc.pid, signal.SIGINT)
        code = run.finish()
    finally:
        if run.proc.poll() is None:
            os.killpg(run.proc.pid, signal.SIGKILL)
    assert code == 130, run.stderr
    reports = json.loads((out / "reports.json").read_text())
    assert set(reports) == set(NODE_NAMES), run.stderr
    states = {j: reports[j].get("state") for j in JOINTS}
    assert all(s in ("STOPPED", "BRAKED") for s in states.values()), states
    assert reports["plant"]["brakes"] == [1] * 7, reports["plant"]
    assert processes_mentioning(str(out)) == []


def test_a_launch_whose_plant_dies_lists_the_fault_records_and_puts_them_in_the_capture(
        tmp_path):
    from mcap.reader import make_reader
    out = tmp_path / "run"
    capture = tmp_path / "run.mcap"
    run = Background("launch", "--interface", "udp_multicast", "--port", random_udp_port(),
                     "--duration-s", "60", "--timeout-ms", "300", "--out", out,
                     "--record", capture)
    try:
        run.wait_for_cycles(100)
        plant = [pid for pid in processes_mentioning(str(out / "logs" / "run_config.json"))
                 if b"\0plant\0" in Path(f"/proc/{pid}/cmdline").read_bytes()]
        assert len(plant) == 1, plant
        os.kill(plant[0], signal.SIGKILL)
        code = run.finish(timeout_s=120)
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
    assert code == 1, run.stderr
    reports = json.loads((out / "reports.json").read_text())
    recorded = {n: r["fault_record"] for n, r in reports.items() if r.get("fault_record")}
    assert set(JOINTS) <= set(recorded), (recorded, run.stderr)
    lines = [line for line in run.out if line.startswith("fault record: ")]
    assert len(lines) == len(recorded), run.stdout
    for name, path in recorded.items():
        assert Path(path) == (out / "faults" / f"{name}.csv").resolve()
        want = f"fault record: {out / 'faults' / f'{name}.csv'} ({name}: {reports[name]['failure']})"
        assert want + "\n" in lines, (want, lines)
    summary = (out / "summary.txt").read_text()
    assert all(line in summary for line in lines)
    with capture.open("rb") as f:
        attachments = {a.name: a for a in make_reader(f).iter_attachments()}
    for name, path in recorded.items():
        a = attachments[f"fault_record/{name}.csv"]
        assert a.media_type == "text/csv" and a.data == Path(path).read_bytes()
        assert a.log_time == Path(path).stat().st_mtime_ns
