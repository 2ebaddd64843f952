"""robot_emu.guest (tools/vcan_guest.py): real SocketCAN (vcan0/vcan1, CAN FD) in a QEMU guest.

Each guest boot costs seconds and a Python process there ~3-10 s of
imports, so the guest tests share two boots: one shell script whose output
several tests read, and one python-can run. The rest needs no guest.
"""
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from conftest import require

from robot_emu import guest as vg
from robot_emu.guest.cli import build_parser
from robot_emu.guest.initramfs import _Cpio
from robot_emu.guest.qemu import _command_script

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "vcan_guest.py"


def require_guest():
    ok, reason = vg.guest_available(prepare_if_missing=True)
    require(ok, reason)


# --- no guest needed -------------------------------------------------------------

def test_cli_help_documents_every_option():
    out = subprocess.run([sys.executable, str(TOOL), "--help"], capture_output=True,
                         text=True, check=True).stdout
    for opt in ("--prepare", "--check", "--timeout-s", "--cwd", "--env", "--memory-mb", "--smp",
                "--keep-logs"):
        assert opt in out
    parser = build_parser()
    for action in parser._actions:
        assert action.help, f"option {action.option_strings or action.dest} has no help"


def test_guest_env_keeps_path_and_puts_tmpdir_on_scratch(monkeypatch):
    monkeypatch.setenv("PATH", "/some/venv/bin:/usr/bin:/bin")
    monkeypatch.setenv("CI", "true")
    monkeypatch.setenv("SECRET_OF_THE_HOST", "x")
    env = vg.guest_env({"EXTRA": "a b"})
    assert env["PATH"] == "/some/venv/bin:/usr/bin:/bin"
    assert env["CI"] == "true" and env["EXTRA"] == "a b"
    assert env["TMPDIR"] == vg.GUEST_SCRATCH and not env["TMPDIR"].startswith("/tmp")
    assert "SECRET_OF_THE_HOST" not in env
    with pytest.raises(ValueError):
        vg.guest_env({"A=B": "1"})


def test_command_script_quotes_arguments():
    script = _command_script(["printf", "%s|", "a b", "'q'", "$HOME", ""], "/a dir",
                                {"K": "v w"})
    # Run the generated exec line on the host (minus the guest-only redirections).
    line = [ln for ln in script.splitlines() if ln.startswith("exec /")][0]
    out = subprocess.run(["sh", "-c", line[len("exec "):]], capture_output=True, text=True)
    assert out.stdout == "a b|'q'|$HOME||"
    assert "cd '/a dir' || exit 125" in script


def test_cpio_writer_is_readable_by_cpio(tmp_path):
    require(shutil.which("cpio") is not None or shutil.which("busybox") is not None,
            "neither cpio nor busybox to list an archive")
    c = _Cpio()
    c.dir("bin")
    c.file("bin/hello", b"hi\n", 0o755)
    c.chardev("console", 5, 1)
    (tmp_path / "a.cpio").write_bytes(c.finish())
    lister = ["cpio", "-it"] if shutil.which("cpio") else ["busybox", "cpio", "-t"]
    with open(tmp_path / "a.cpio", "rb") as f:
        names = subprocess.run(lister, stdin=f, capture_output=True, text=True).stdout.split()
    assert names == ["bin", "bin/hello", "console"]


# --- one guest boot: a shell script, several checks ---------------------------------

# Wait (up to 30 s) until some socket has a CAN receiver on device $1: a
# background candump takes a while to start in the slow guest.
WAIT_RX = r"""
wait_rx() {
    i=0
    until cat /proc/net/can/rcvlist_* | grep -q "^ *$1 "; do
        i=$((i + 1)); [ $i -gt 300 ] && { echo "no receiver on $1" >&2; return 1; }
        sleep 0.1
    done
}
"""

SHELL_SCRIPT = WAIT_RX + r"""
echo '== vcan0'; ip -details link show vcan0
echo '== vcan1'; ip -details link show vcan1
echo '== lo'; ip link show lo; ip route show 224.0.0.0/4
echo '== candump'
timeout 60 candump -L -n 4 vcan0 > "$TMPDIR/dump" &
wait_rx vcan0
cansend vcan0 123##1AABBCC
cansend vcan0 123##1AABBCC
cansend vcan0 123##1AABBCC
cansend vcan0 123#DEADBEEF
wait
cat "$TMPDIR/dump"
echo '== fs'
grep -c ' /tmp ' /proc/mounts
echo "TMPDIR=$TMPDIR"; touch "$TMPDIR/x" && echo scratch-writable
touch /etc/vcan-guest-probe 2>/dev/null && echo host-root-writable || echo host-root-read-only
echo "PWD=$PWD"
echo to-stderr >&2
echo '== end'
exit 7
"""


@pytest.fixture(scope="module")
def shell_run():
    require_guest()
    res = vg.run_in_guest(["sh", "-c", SHELL_SCRIPT], timeout_s=240, cwd=str(ROOT))
    assert not res.timed_out, f"guest timed out; stdout so far:\n{res.stdout}\n{res.stderr}"
    sections, name = {}, None
    for line in res.stdout.splitlines():
        if line.startswith("== "):
            name = line[3:]
            sections[name] = []
        elif name is not None:
            sections[name].append(line)
    return res, {k: "\n".join(v) for k, v in sections.items()}


@pytest.mark.parametrize("dev", ["vcan0", "vcan1"])
def test_vcan_is_up_with_fd_mtu(shell_run, dev):
    _, sec = shell_run
    text = sec[dev]
    assert re.search(rf"^\d+: {dev}: <[^>]*\bUP\b[^>]*> mtu 72 ", text, re.M), text
    assert "link/can" in text and "\n    vcan " in text, text


def test_candump_captures_fd_and_classic_frames(shell_run):
    _, sec = shell_run
    lines = sec["candump"].splitlines()
    assert len(lines) == 4, lines
    fd = [ln for ln in lines if re.fullmatch(r"\(\d+\.\d+\) vcan0 123##[0-9A-F]AABBCC", ln)]
    assert len(fd) == 3, lines
    for ln in fd:  # the flags nibble carries BRS (0x1); 6.x kernels may add FDF (0x4)
        assert int(ln.split("##")[1][0], 16) & 0x1
    assert re.fullmatch(r"\(\d+\.\d+\) vcan0 123#DEADBEEF", lines[3]), lines


def test_lo_is_up_with_a_multicast_route(shell_run):
    _, sec = shell_run
    assert re.search(r"lo: <[^>]*MULTICAST[^>]*\bUP\b", sec["lo"]), sec["lo"]
    assert "224.0.0.0/4 dev lo" in sec["lo"]


def test_scratch_is_writable_and_tmp_is_not_covered(shell_run):
    _, sec = shell_run
    fs = sec["fs"].splitlines()
    assert fs[0] == "0", "a file system is mounted over /tmp in the guest"
    assert f"TMPDIR={vg.GUEST_SCRATCH}" in fs and "scratch-writable" in fs
    assert "host-root-read-only" in fs
    assert f"PWD={ROOT}" in fs


def test_exit_status_and_stderr_come_back(shell_run):
    res, sec = shell_run
    assert res.returncode == 7
    assert res.stderr.strip() == "to-stderr"
    assert "end" in sec
    assert 0 < res.boot_s < res.wall_s


# --- one more boot: python-can on socketcan, with the host's (venv) python ---------

PYCAN_SCRIPT = textwrap.dedent(r"""
    import subprocess, sys
    import can

    print("PREFIX", sys.prefix)
    flt = [{"can_id": 0x321, "can_mask": 0x7FF, "extended": False}]
    with can.Bus(interface="socketcan", channel="vcan0", fd=True, can_filters=flt) as bus, \
            can.Bus(interface="socketcan", channel="vcan1", fd=True) as other:
        # a real peer sends two frames; the kernel filter lets only 0x321 through
        subprocess.run(["cansend", "vcan0", "322#01"], check=True)
        subprocess.run(["cansend", "vcan0", "321##1" + "11" * 12], check=True)
        m = bus.recv(10.0)
        print("RX", hex(m.arbitration_id), m.is_fd, m.bitrate_switch, len(m.data), m.data.hex())
        print("RX2", bus.recv(0.5))
        bus.send(can.Message(arbitration_id=0x456, data=bytes(range(64)), is_fd=True,
                             bitrate_switch=True, is_extended_id=False))
        print("VCAN1", other.recv(0.2))
    print("DONE")
""")


def test_python_can_socketcan_in_the_guest():
    require(importlib.util.find_spec("can") is not None, "python-can is not installed")
    require_guest()
    venv_bin = os.path.dirname(sys.executable)
    script = WAIT_RX + (
        'timeout 120 candump -L -n 1 vcan0,456:7FF > "$TMPDIR/dump" & wait_rx vcan0\n'
        'python -c "$PYCAN_SCRIPT"; rc=$?; wait; echo "== candump"; cat "$TMPDIR/dump"\n'
        'exit $rc\n')
    res = vg.run_in_guest(["sh", "-c", script], timeout_s=300, cwd=str(ROOT),
                          env={"PATH": venv_bin + os.pathsep + os.environ.get("PATH", ""),
                               "PYCAN_SCRIPT": PYCAN_SCRIPT})
    assert res.returncode == 0, res.stdout + res.stderr
    out = res.stdout.splitlines()
    assert f"PREFIX {sys.prefix}" in out  # the host's venv python ran in the guest
    assert "RX 0x321 True True 12 " + "11" * 12 in out
    assert "RX2 None" in out and "VCAN1 None" in out and "DONE" in out
    dump = out[out.index("== candump") + 1:]
    assert len(dump) == 1 and re.fullmatch(
        r"\(\d+\.\d+\) vcan0 456##[0-9A-F]" + bytes(range(64)).hex().upper(), dump[0]), dump
