#!/usr/bin/env python3
"""Run one command in a throwaway QEMU guest that has real SocketCAN.

    python tools/vcan_guest.py --prepare          fetch the kernel, build the initramfs
    python tools/vcan_guest.py --check            what is there and what is missing
    python tools/vcan_guest.py -- candump -n 1 vcan0

The runner is the package ``robot_emu.guest`` (how the guest is put together
is in its docstring); this script only puts the repository on the path, so it
runs with the standard library alone, before any venv exists.
"""
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from robot_emu.guest.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
