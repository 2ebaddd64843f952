"""A live view of the buses in Foxglove: the capture's channels, served as they happen.

``LiveView`` takes raw frames (``CapturedFrame``) as a recorder would and
serves, over the Foxglove WebSocket protocol (the Foxglove SDK's server,
PyPI ``foxglove-sdk``), exactly what a capture holds: the raw frames on
``/<channel>/from_can_bus[_fd]`` and the decoded channels of
``robot_bus.capture.decoded`` (joint states, motor states, joint status,
set-points, bus statistics), with the same ROS 2 schemas and CDR encoding.
A Foxglove layout made for a capture (the shipped
``robot_bus/data/robot_emu.foxglove-layout.json``) works live unchanged.

Decoded messages of a cycle go out once the cycle is closed, ``late_cycles``
(default 2 here, 8 in a capture) cycles after the next one began: a live
plot trails the bus by that many milliseconds.

The server listens on 127.0.0.1 unless told otherwise: nothing leaves this
machine by default.
"""
from __future__ import annotations

from typing import Mapping

from . import ros2
from .decoded import DECODED_TOPICS, TOPIC_TYPES, CycleDecoder
from .frames import CaptureError, CapturedFrame

DEFAULT_PORT = 8765                  # Foxglove's default WebSocket port
DEFAULT_HOST = "127.0.0.1"
LIVE_LATE_CYCLES = 2
# messages queued per client before the oldest are dropped: ~1 s of both buses at 1 kHz
# (23 raw frames and 5 decoded messages a cycle; the SDK's default of 1024 is ~40 ms)
BACKLOG_MESSAGES = 32768


def _foxglove():
    try:
        import foxglove
    except ImportError as exc:
        raise CaptureError(f"the live view needs the Foxglove SDK: pip install "
                           f"'foxglove-sdk>=0.30' ({exc})") from None
    return foxglove


class LiveView:
    """Frames in, Foxglove WebSocket channels out (see the module docstring)."""

    def __init__(self, roles: Mapping[str, str], *, host: str = DEFAULT_HOST,
                 port: int = DEFAULT_PORT, late_cycles: int = LIVE_LATE_CYCLES,
                 backlog_messages: int = BACKLOG_MESSAGES, name: str = "robot-emu"):
        fg = self._fg = _foxglove()
        self._decoder = CycleDecoder(roles, late_cycles=late_cycles)
        self._context = fg.Context()          # this view's channels only, not the process's
        try:
            self.server = fg.start_server(name=name, host=host, port=port,
                                          context=self._context,
                                          message_backlog_size=backlog_messages)
        except Exception as exc:   # the SDK raises its own error type for a busy port
            raise CaptureError(f"cannot serve the live view on {host}:{port}: {exc} "
                               f"(another server there? pick --foxglove-port)") from None
        self.host = host
        self._channels: dict[str, object] = {}
        self.frames = 0
        self.messages = 0
        # every channel a client may want, advertised from the start (Foxglove lists them
        # before the first cycle; more raw topics come as frames of other kinds arrive)
        for topic in DECODED_TOPICS:
            type_name = TOPIC_TYPES[topic]
            self._channel(topic, type_name, ros2.DECODED_SCHEMAS[type_name])
        for channel in roles:
            for is_fd in (False, True):
                self._channel(*ros2.raw_channel_of(CapturedFrame(0, channel, 0, b"",
                                                                 is_fd=is_fd)))

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def url(self) -> str:
        """Where Foxglove connects (Open connection > Foxglove WebSocket)."""
        return f"ws://{self.host}:{self.port}"

    def _channel(self, topic: str, type_name: str, schema_text: str):
        ch = self._channels.get(topic)
        if ch is None:
            fg = self._fg
            ch = fg.Channel(topic, message_encoding=ros2.MESSAGE_ENCODING,
                            schema=fg.Schema(name=type_name, encoding=ros2.SCHEMA_ENCODING,
                                             data=schema_text.encode()),
                            context=self._context)
            self._channels[topic] = ch
        return ch

    def feed(self, frame: CapturedFrame) -> None:
        topic, type_name, schema_text = ros2.raw_channel_of(frame)
        self._channel(topic, type_name, schema_text).log(ros2.encode_frame(frame),
                                                         log_time=frame.time_ns)
        self.frames += 1
        self._publish(self._decoder.feed(frame))

    def _publish(self, messages) -> None:
        for topic, type_name, t_ns, msg in messages:
            ch = self._channel(topic, type_name, ros2.DECODED_SCHEMAS[type_name])
            ch.log(ros2.encoder_for(type_name)(msg), log_time=t_ns)
            self.messages += 1

    def flush(self) -> None:
        """Publish the cycles still open (the end of a run)."""
        self._publish(self._decoder.finish())

    def close(self) -> None:
        """Publish the cycles still open, then stop the server."""
        self.flush()
        self.server.stop()
