"""Regression replay: a capture's recorded robot-controller frames into live nodes.

``robot-emu replay IN.mcap --as robot-controller --check`` plays only what the
recorded robot controller sent (NMT, SYNC, COMMAND, SDO requests, its
heartbeat and EMCY) into live joint DSPs and a live plant, and compares their
answers (STATUS, SENSORS, MOTOR_TORQUE, SDO responses, EMCY, the deterministic
heartbeats) with the recorded ones.  ``--joint N`` (``--as
robot-controller,plant``) also plays the recorded SENSORS of axis N into one
live joint DSP and compares its MOTOR_TORQUE, STATUS and SDO responses.

Lockstep: a recorded controller frame is sent only when the live answers
recorded before it have arrived (or ``--answer-timeout-s`` passed: they are
missing), as the recorded controller itself waited for them; so cycle k's
frames go out when cycle k-1's answers are in, and each start-up SDO request
after the previous answer of its node.  Answers are matched by COB-ID and
cycle (cyclic frames carry theirs) or by their order per COB-ID (SDO, EMCY,
heartbeats), never by arrival time, so the interleaving of the two buses does
not matter.  With the fixed-point kernel in lockstep the answers are
bit-identical; a difference is reported with its cycle, frame and the field
(decoded with ``robot_bus.protocol.decode``), both values raw and in units.

Live nodes: by default built from the capture's ``run_config.json`` and run
in this process over python-can ``virtual`` buses (deterministic and fast);
with ``--interface udp_multicast|socketcan`` they are started as processes
(``robot_emu.launcher``), or, with ``--no-launch``, they are yours on that bus.

Modules: ``fields`` (a frame's fields and their differences), ``plan`` (what
is compared), ``live`` (the live nodes), ``engine`` (the check), ``cli``
(``replay --check``'s flags).
"""
from __future__ import annotations

from .cli import EXIT_DIFFERENT, EXIT_IDENTICAL, add_arguments, parse_roles, read_run_config, run
from .engine import FOREIGN_INPUT, FOREIGN_REACTION, CheckReport, check_capture
from .fields import FieldDifference, field_differences, frame_fields
from .live import BusLive, InProcessLive
from .plan import Difference, Plan

__all__ = ["BusLive", "CheckReport", "Difference", "EXIT_DIFFERENT", "EXIT_IDENTICAL",
           "FOREIGN_INPUT", "FOREIGN_REACTION", "FieldDifference", "InProcessLive", "Plan",
           "add_arguments", "check_capture", "field_differences", "frame_fields", "parse_roles",
           "read_run_config", "run"]
