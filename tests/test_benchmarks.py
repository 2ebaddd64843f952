"""The benchmarks under tools/ run, in their shortest settings, and write the JSON they
promise, read back here.

Nothing here judges a timing (a shared host is too noisy for that; the benchmarks are
the judge and say so in their tables): these tests keep the judges working as the
code under them changes.
"""
import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_tool(script: str, *args: str, timeout_s: float = 240.0) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / script), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout_s)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_bench_kernel_writes_each_row_of_its_table(tmp_path):
    out = tmp_path / "kernel.json"
    proc = run_tool("bench_kernel.py", "--quick", "--repeats", "1", "--cycles", "50",
                    "--json", str(out))
    record = json.loads(out.read_text())
    names = [r["name"] for r in record["rows"]]
    assert "jlq_step, 1 joint" in names and "jlf_step, 1 joint" in names
    for row in record["rows"]:
        assert positive(row["median"]) and positive(row["min"]), row
        assert row["name"] in proc.stdout            # the JSON is the table's rows
    assert positive(record["goal"]["fixed_x"]) and positive(record["goal"]["float_x"])
    assert record["goal"]["met"] == (min(record["goal"]["fixed_x"], record["goal"]["float_x"])
                                     >= record["goal"]["real_time_factor"])


def test_bench_bus_measures_every_node_in_process_and_over_udp_multicast(tmp_path):
    out, png = tmp_path / "bus.json", tmp_path / "latency.png"
    run_tool("bench_bus.py", "--transport", "direct,udp_multicast", "--repeats", "1",
             "--lockstep-cycles", "40", "--realtime-s", "0.2", "--json", str(out),
             "--png", str(png))
    record = json.loads(out.read_text())
    from robot_bus.frames import NODE_NAMES
    for transport in ("direct", "udp_multicast"):
        lockstep = record["results"][transport]["lockstep"]
        assert positive(lockstep["cycles_per_s"]), lockstep
        assert lockstep["failures"] == [] and lockstep["cycles"] == 40, lockstep
        assert set(lockstep["cpu_s_per_cycle"]) == set(NODE_NAMES), lockstep
        assert all(positive(v) for v in lockstep["cpu_s_per_cycle"].values()), lockstep
    realtime = record["results"]["udp_multicast"]["realtime"]
    assert 0.0 <= realtime["miss_rate"] <= 1.0, realtime
    probe = realtime["host_probe"]           # one pinned probe per CPU, woken every 1 ms
    import os
    assert probe["cpus"] == len(os.sched_getaffinity(0)), probe
    assert probe["late"]["n"] >= probe["cpus"] * 100 and probe["late"]["p50"] >= 0, probe
    assert 0 <= probe["misses_in_stalls"][0] <= realtime["slots"][0] - realtime["on_time"][0]
    assert positive(record["results"]["_single_process_loop"]["cycles_per_s"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_capture_writes_its_recording_and_replay_rows(tmp_path):
    out = tmp_path / "capture.json"
    run_tool("bench_capture.py", "--only", "record", "--quick", "--json", str(out))
    record = json.loads(out.read_text())["record"]
    assert record["rows"] and all(positive(r["frames_per_s"]) for r in record["rows"])
    assert all(r["drops"] >= 0 for r in record["rows"])


def test_bench_bus_counts_a_deadline_miss_in_a_host_stall_only_when_they_overlap():
    import importlib.util
    import numpy as np
    spec = importlib.util.spec_from_file_location("bench_bus", ROOT / "tools" / "bench_bus.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    # the probe woke 3 ms late at t = 10.005 s (it slept through 10.002 .. 10.005), on time else
    probe = {"wall_s": np.array([10.001, 10.005, 10.006]), "late_s": np.array([2e-5, 3e-3, 1e-5])}
    stalls = bench.host_stalls(probe)
    assert stalls == [(10.005 - 3e-3, 10.005)]
    analysis = {"missed_sync_t": [10.0015, 10.0040, 10.0200],    # in, in, out of the stall
                "sync_gaps": [(10.0030, 10.0070),                 # 3 slots skipped, overlaps
                              (10.0300, 10.0340)]}                # 3 skipped, does not
    assert bench.misses_in_stalls(analysis, stalls) == 2 + 3
