#!/usr/bin/env python3
"""Inject each fault of the fault table into a real-time run and print what happened.

The runs are the nine nodes on simulated CAN FD buses (robot_emu.fault_table):
deterministic, so the table is the same on every machine and docs/protocol.md
carries it between ``<!-- BEGIN generated: fault-table -->`` markers.

    python tools/fault_table.py                 the table (Markdown)
    python tools/fault_table.py --json          every measurement as JSON
    python tools/fault_table.py --only joint-killed,command-lost
    python tools/fault_table.py --write         rewrite the table in docs/protocol.md
    python tools/fault_table.py --check         exit 1 if docs/protocol.md is out of date
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from robot_emu.fault_table import CASE_BY_KEY, CASES, format_table, measure_all  # noqa: E402

DOC_PATH = ROOT / "docs" / "protocol.md"
SECTION = "fault-table"
_MARKERS = re.compile(rf"(<!-- BEGIN generated: {SECTION} -->\n)(.*?)(<!-- END generated: "
                      rf"{SECTION} -->)", re.S)


def render_doc(text: str, table: str) -> str:
    if not _MARKERS.search(text):
        raise SystemExit(f"fault_table: {DOC_PATH.name} lacks <!-- BEGIN generated: {SECTION} "
                         f"--> ... <!-- END generated: {SECTION} -->")
    return _MARKERS.sub(lambda m: m.group(1) + table + "\n" + m.group(3), text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", metavar="KEYS",
                    help=f"comma list of faults ({', '.join(c.key for c in CASES)})")
    ap.add_argument("--json", action="store_true", help="measurements as JSON on stdout")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help="rewrite the table in docs/protocol.md")
    mode.add_argument("--check", action="store_true",
                      help="exit 1 if docs/protocol.md's table is out of date")
    args = ap.parse_args(argv)
    keys = None
    if args.only:
        keys = [k.strip() for k in args.only.split(",") if k.strip()]
        unknown = [k for k in keys if k not in CASE_BY_KEY]
        if unknown:
            print(f"error: unknown fault {unknown[0]!r}; known: {', '.join(CASE_BY_KEY)}",
                  file=sys.stderr)
            return 2
        if args.write or args.check:
            print("error: --write/--check take the whole table, not --only", file=sys.stderr)
            return 2
    t0 = time.monotonic()

    def progress(r):
        print(f"  {r.key:<24} detected after {r.detected_after_cycles} cycles, "
              f"safe after {r.safe_after_ms} ms  ({time.monotonic() - t0:.0f} s)", file=sys.stderr)
    results = measure_all(keys, progress)
    table = format_table(results)
    if args.json:
        print(json.dumps([r.to_dict() for r in results], indent=1))
    else:
        print(table)
    if args.write or args.check:
        text = DOC_PATH.read_text()
        new = render_doc(text, table)
        if args.check:
            if new != text:
                print(f"{DOC_PATH.name}: the fault table is out of date; run "
                      f"python tools/fault_table.py --write", file=sys.stderr)
                return 1
            return 0
        DOC_PATH.write_text(new)
        print(f"wrote {DOC_PATH.relative_to(ROOT)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
