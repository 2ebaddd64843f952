"""Every place this project reaches into a library's private parts, in one module.

Each reach names the library versions it is known for (pyproject.toml bounds
the same versions) and fails loudly, with ``CompatError`` naming the library,
its version and what is missing, when the library changed inside.  ``check()``
runs every self-check at once (a test calls it); each function also checks
what it touches when it is called.

- python-can: the udp_multicast bus keeps its socket and send destination in
  ``bus._multicast`` (a node reads and writes datagrams on that socket, with a
  kernel filter; the recorder reads kernel timestamps); ``ASCWriter`` formats
  its header in ``_format_header_datetime`` (overridden to zero-pad the
  milliseconds); ``SqliteWriter`` drains its queue in ``_writer_thread``.
- mcap: ``Writer`` keeps its chunk builder, statistics and chunk finalizer in
  name-mangled fields; the capture writer swaps in a faster chunk builder
  (``mcap._chunk_builder.ChunkBuilder``'s subclass).
- mcap_ros2: the ROS 2 message (de)serializers of ``mcap_ros2._dynamic``.
"""
from __future__ import annotations

import socket
from importlib import metadata

from .protocol import RobotBusError

# distribution -> [lowest, first unknown) (major, minor) release
SUPPORTED = {"python-can": ((4, 3), (5, 0)), "mcap": ((1, 6), (2, 0)),
             "mcap-ros2-support": ((0, 6), (1, 0))}


class CompatError(RobotBusError):
    """A library no longer has the private part this project relies on."""


def version_of(distribution: str) -> tuple[int, int]:
    major, minor = metadata.version(distribution).split(".")[:2]
    return int(major), int("".join(c for c in minor if c.isdigit()) or 0)


def known_versions(distribution: str) -> str:
    """The releases of ``distribution`` this module knows, as text ("4.3 to <5.0")."""
    lo, hi = SUPPORTED[distribution]
    return f"{lo[0]}.{lo[1]} to <{hi[0]}.{hi[1]}"


def _changed(distribution: str, what: str) -> CompatError:
    return CompatError(f"{distribution} {metadata.version(distribution)} has no {what} "
                       f"(known for {known_versions(distribution)}); "
                       f"robot_bus/compat.py needs updating")


def supported(distribution: str) -> bool:
    lo, hi = SUPPORTED[distribution]
    return lo <= version_of(distribution) < hi


# --- python-can ---------------------------------------------------------------------

def udp_multicast_socket(bus) -> socket.socket:
    """The UDP socket of a python-can udp_multicast bus."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if not isinstance(sock, socket.socket):
        raise _changed("python-can", "socket at udp_multicast bus._multicast._socket")
    return sock


def udp_multicast_destination(bus) -> tuple:
    """Where a python-can udp_multicast bus sends its datagrams (group, port, ...)."""
    dest = getattr(getattr(bus, "_multicast", None), "_send_destination", None)
    if not (isinstance(dest, tuple) and len(dest) >= 2):
        raise _changed("python-can", "destination at udp_multicast bus._multicast._send_destination")
    return dest


def asc_writer_class():
    """python-can's ASCWriter with the header's milliseconds zero-padded.

    python-can 4.6 writes the start's milliseconds unpadded: 32 ms becomes
    ``:58.32``, which every ASC reader (python-can's own included) takes for 320 ms,
    so a file started in the first 100 ms of a second comes back up to ~0.9 s late.
    """
    import can
    if not callable(getattr(can.ASCWriter, "_format_header_datetime", None)):
        raise _changed("python-can", "ASCWriter._format_header_datetime")

    class ASCWriter(can.ASCWriter):
        __doc__ = asc_writer_class.__doc__

        def _format_header_datetime(self, dt) -> str:
            return dt.strftime(self.FORMAT_DATE.format(f"{dt.microsecond // 1000:03d}"))

    return ASCWriter


def sqlite_writer_busy(writer) -> bool:
    """Whether python-can's SqliteWriter still has queued messages its thread will
    write (its thread ends after the batch in hand once stop() is called)."""
    thread = getattr(writer, "_writer_thread", None)
    if thread is None or not hasattr(thread, "is_alive"):
        raise _changed("python-can", "SqliteWriter._writer_thread")
    return not writer.buffer.empty() and thread.is_alive()


# --- mcap ---------------------------------------------------------------------------

def mcap_chunk_builder_class():
    """mcap's ChunkBuilder (private module), to subclass."""
    try:
        from mcap._chunk_builder import ChunkBuilder
    except ImportError as exc:
        raise _changed("mcap", "mcap._chunk_builder.ChunkBuilder") from exc
    return ChunkBuilder


def mcap_install_chunk_builder(writer, builder):
    """Put ``builder`` in place of an mcap Writer's own chunk builder (before start());
    returns (builder, the writer's statistics, its finalize-chunk callable)."""
    try:
        own = writer._Writer__chunk_builder
        statistics = writer._Writer__statistics
        finalize = writer._Writer__maybe_finalize_chunk
    except AttributeError as exc:
        raise _changed("mcap", f"Writer field {exc.name or exc}") from exc
    if not isinstance(own, mcap_chunk_builder_class()):
        raise _changed("mcap", "ChunkBuilder in Writer.__chunk_builder")
    writer._Writer__chunk_builder = builder
    return builder, statistics, finalize


# --- mcap_ros2 ----------------------------------------------------------------------

def ros2_serializer(type_name: str, schema_text: str):
    """mcap_ros2's serializer of one ROS 2 message type (a callable: dict -> bytes)."""
    try:
        from mcap_ros2._dynamic import serialize_dynamic
    except ImportError as exc:
        raise _changed("mcap-ros2-support", "mcap_ros2._dynamic.serialize_dynamic") from exc
    return serialize_dynamic(type_name, schema_text)[type_name]


def ros2_deserializer(type_name: str, schema_text: str):
    """mcap_ros2's deserializer of one ROS 2 message type (a callable: bytes -> message)."""
    try:
        from mcap_ros2._dynamic import generate_dynamic
    except ImportError as exc:
        raise _changed("mcap-ros2-support", "mcap_ros2._dynamic.generate_dynamic") from exc
    return generate_dynamic(type_name, schema_text)[type_name]


# --- the self-check -----------------------------------------------------------------

def check() -> list[str]:
    """Run every reach once against the installed libraries; returns one line per
    library (name, version, 'ok'); raises CompatError at the first that changed."""
    import io

    import can
    from mcap.writer import Writer

    lines = []
    for distribution in SUPPORTED:
        if not supported(distribution):
            raise CompatError(f"{distribution} {metadata.version(distribution)} is outside "
                              f"{known_versions(distribution)}, the versions "
                              f"robot_bus/compat.py knows")
    bus = can.Bus(interface="udp_multicast", channel="239.74.163.250", port=43999,
                  hop_limit=0, fd=True)
    try:
        udp_multicast_socket(bus)
        udp_multicast_destination(bus)
    finally:
        bus.shutdown()
    asc_writer_class()
    if "_writer_thread" not in can.SqliteWriter.__init__.__code__.co_names:
        raise _changed("python-can", "SqliteWriter._writer_thread")
    lines.append(f"python-can {can.__version__}: ok")
    writer = Writer(io.BytesIO())
    mcap_install_chunk_builder(writer, mcap_chunk_builder_class()())
    lines.append(f"mcap {metadata.version('mcap')}: ok")
    ros2_serializer("std_msgs/String", "string data")
    ros2_deserializer("std_msgs/String", "string data")
    lines.append(f"mcap-ros2-support {metadata.version('mcap-ros2-support')}: ok")
    return lines
