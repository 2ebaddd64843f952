"""Recording a run of the emulator that lives in this process (tests, benchmarks).

``record_in_process`` runs the nine nodes over python-can ``virtual`` buses
(``wiring.run_in_process``) with a listening bus on each channel, and writes
everything they said into a capture, with the run configuration attached, as
``robot-emu launch --record`` would.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from robot_bus.capture.recorder import (PythonCanSource, Recorder, capture_attachments,
                                        capture_metadata)
from robot_bus.capture.writer import Attachment, CaptureWriter
from robot_bus.capture import capture_channel_name
from robot_emu.wiring import NODE_NAMES, RunConfig, prepare, run_in_process


def setup_attachments(config: RunConfig) -> list[Attachment]:
    """The files behind a run configuration: robot model (URDF), drive parameters, gains.

    run_config.json names them (or none: the shipped lwr7); a capture carries the
    files themselves, so it still describes its setup when they have changed or
    it is opened on another machine.
    """
    from importlib import resources
    from robot_emu.config import DEFAULT_GAINS_RESOURCE
    files = [("robot_model.urdf", "application/xml", config.urdf,
              resources.files("robot_model") / "data" / "lwr7.urdf"),
             ("drives.yaml", "application/yaml", config.drives,
              resources.files("robot_model") / "data" / "lwr7_drives.yaml"),
             ("gains.yaml", "application/yaml", config.gains,
              resources.files("robot_emu") / "data" / DEFAULT_GAINS_RESOURCE)]
    out = []
    for name, media, given, shipped in files:
        data = Path(given).read_bytes() if given else shipped.read_bytes()
        out.append(Attachment(name, media, data))
    return out


def decoder_for_sources(sources):
    """The decoded channels' producer (robot_bus.capture.decoded)."""
    from robot_bus.capture.decoded import CycleDecoder
    return CycleDecoder({s.name: s.role for s in sources})


def record_in_process(config: RunConfig, path: str | Path, *, names: Sequence[str] = NODE_NAMES,
                      decoded: bool = True, **writer_options) -> tuple[Path, dict, dict]:
    """Run ``config`` in process and capture both buses: (capture path, reports, nodes)."""
    if config.derived is None:
        config = prepare(config)
    bus = config.bus
    sources = []
    for role in ("robot", "plant"):
        ep = bus.endpoint(role)
        if role == "plant" and ep.same_bus(bus.robot):
            continue
        sources.append(PythonCanSource(capture_channel_name(ep.interface, ep.channel, role),
                                       role, ep, fd=bus.fd))
    writer = CaptureWriter(path, metadata=capture_metadata(bus, sources),
                           attachments=capture_attachments(config.to_json())
                           + setup_attachments(config), **writer_options)
    recorder = Recorder(sources, writer, decoder=decoder_for_sources(sources) if decoded else None)
    try:
        reports, nodes = run_in_process(config, names, via_python_can=True)
        recorder.drain()
        recorder.stop("end of run")
    finally:
        recorder.report.stopped_by = recorder.report.stopped_by or "end of run"
        recorder.finish()
    return Path(path), reports, nodes
