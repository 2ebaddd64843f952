"""The Foxglove live view: a WebSocket client (the ``websockets`` library speaking the
Foxglove WebSocket protocol, subprotocol foxglove.sdk.v1) subscribes to everything the
server advertises and decodes what comes with the advertised schemas (mcap_ros2);
the channels, schemas and messages are those of an MCAP capture of the same frames.
"""
import json
import struct
import threading
import time

import pytest

from conftest import require, short_run

from robot_bus.capture import ros2
from robot_bus.capture.decoded import DECODED_TOPICS, JOINT_STATES_TOPIC
from robot_bus.capture.reader import Capture
from robot_bus.transport import bus_config

SUBPROTOCOL = "foxglove.sdk.v1"          # the Foxglove WebSocket protocol, as the SDK names it
OP_MESSAGE_DATA = 0x01


def _deps():
    try:
        import foxglove  # noqa: F401
        import websockets.sync.client  # noqa: F401
    except ImportError as exc:
        require(False, f"the live view tests need foxglove-sdk and websockets ({exc}): "
                       f"pip install -e '.[test]'")


class Client(threading.Thread):
    """Subscribes to every advertised channel; keeps (topic, log time, payload)."""

    def __init__(self, url: str):
        super().__init__(daemon=True)
        from websockets.sync.client import connect
        self.ws = connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10)
        self.channels: dict[int, dict] = {}
        self.by_sub: dict[int, dict] = {}
        self.messages: list[tuple[str, int, bytes]] = []
        self.subscribed = threading.Event()
        self.stop = False

    def run(self):
        with self.ws:
            self._read()

    def _read(self):
        next_sub = 1
        while not self.stop:
            try:
                data = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:        # the server closed
                return
            if isinstance(data, str):
                msg = json.loads(data)
                if msg["op"] == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        self.channels[ch["id"]] = ch
                        self.by_sub[next_sub] = ch
                        subs.append({"id": next_sub, "channelId": ch["id"]})
                        next_sub += 1
                    self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    if {c["topic"] for c in self.channels.values()} >= set(DECODED_TOPICS):
                        self.subscribed.set()
                continue
            assert data[0] == OP_MESSAGE_DATA, data[:1]
            sub, log_time = struct.unpack_from("<IQ", data, 1)
            self.messages.append((self.by_sub[sub]["topic"], log_time, bytes(data[13:])))


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    from robot_emu.capture_run import record_in_process
    cfg = short_run(0.1, 0.02, 0.05, bus=bus_config("virtual"))
    path, _reports, _nodes = record_in_process(cfg, tmp_path_factory.mktemp("live") / "run.mcap")
    return path


def test_a_websocket_client_gets_the_channels_schemas_and_messages_of_a_capture(capture):
    _deps()
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from robot_bus.capture.live import LiveView
    cap = Capture(capture)
    frames = list(cap.frames())
    view = LiveView({"robot_bus": "robot", "plant_bus": "plant"}, port=0)
    client = Client(view.url)
    client.start()
    try:
        assert client.subscribed.wait(10), "the decoded channels were not advertised"
        time.sleep(0.5)                # the server takes the subscriptions
        for f in frames:
            view.feed(f)
        view.flush()                   # the last cycles go out
        sent = view.frames + view.messages
        deadline = time.monotonic() + 20
        while len(client.messages) < sent and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        view.close()
        client.stop = True
        client.join(5)
    assert len(client.messages) == sent, (len(client.messages), sent)

    # the channels and schemas: a capture's, topic for topic
    with open(capture, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        in_capture = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
    live_topics = {ch["topic"]: ch for ch in client.channels.values()}
    used = {topic for topic, _, _ in client.messages}
    for topic in used:
        ch, schema = live_topics[topic], in_capture[topic]
        assert (ch["encoding"], ch["schemaEncoding"], ch["schemaName"], ch["schema"]) == \
            ("cdr", "ros2msg", schema.name, schema.data.decode()), topic
    assert used == set(in_capture) - {t for t in in_capture if "recorder" in t}

    # the raw frames, byte for byte, in order
    raw = [(t, payload) for topic, t, payload in client.messages
           if ros2.parse_raw_topic(topic) is not None]
    assert [ros2.decode_frame(payload, is_fd=f.is_fd, log_time_ns=t) for (t, payload), f
            in zip(raw, frames)] == frames

    # the decoded joint states: as the capture holds them
    factory = DecoderFactory()
    schema = in_capture[JOINT_STATES_TOPIC]
    decode = factory.decoder_for("cdr", schema)
    live = [(t, decode(payload)) for topic, t, payload in client.messages
            if topic == JOINT_STATES_TOPIC]
    recorded = [(t, m) for topic, t, m in cap.decoded([JOINT_STATES_TOPIC])]
    assert len(live) == len(recorded) > 10
    for (t_live, a), (t_rec, b) in zip(live, recorded):
        assert t_live == t_rec
        assert list(a.position) == pytest.approx(list(b.position), nan_ok=True)
        assert list(a.effort) == pytest.approx(list(b.effort), nan_ok=True)


def test_the_shipped_layout_is_what_the_tool_builds_and_plots_live_topics():
    _deps()
    import importlib.util
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("make_foxglove_layout",
                                                  root / "tools" / "make_foxglove_layout.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    assert tool.LAYOUT_PATH.read_text() == tool.render(), \
        "robot_emu.foxglove-layout.json is out of date: run python tools/make_foxglove_layout.py"
    layout = json.loads(tool.LAYOUT_PATH.read_text())
    plots = layout["content"]["items"]
    assert len(plots) == 7
    values = [s["value"] for item in plots for s in item["content"]["config"]["paths"]]
    assert values[:3] == ["/robot_emu/joint_states.position[0]",
                          "/robot_emu/set_points.q2d_rad[0]",
                          "/robot_emu/joint_states.effort[0]"]
    assert all(v.split(".")[0] in DECODED_TOPICS for v in values)


def test_monitor_foxglove_serves_a_live_run(tmp_path):
    """`robot-emu monitor --foxglove` beside a short run over udp_multicast: a client gets
    joint states while the robot moves, and the monitor ends with the run."""
    _deps()
    import socket
    import subprocess
    import sys
    from robot_emu.cli import main
    with socket.socket() as s:           # a free port for the server
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    udp = str(30000 + port % 20000)
    monitor = subprocess.Popen(
        [sys.executable, "-m", "robot_emu", "monitor", "--interface", "udp_multicast",
         "--port", udp, "--foxglove", "--foxglove-port", str(port), "--until-stop",
         "--duration-s", "120", "--lines"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    client = None
    try:
        deadline = time.monotonic() + 60
        while client is None and time.monotonic() < deadline and monitor.poll() is None:
            try:
                client = Client(f"ws://127.0.0.1:{port}")
            except OSError:
                time.sleep(0.2)
        assert client is not None, f"monitor --foxglove did not serve: {monitor.stderr.read()}"
        client.start()
        assert client.subscribed.wait(10)
        time.sleep(0.5)
        assert main(["launch", "--interface", "udp_multicast", "--port", udp, "--duration-s",
                     "0.3", "--quiet", "--out", str(tmp_path / "run")]) == 0
        assert monitor.wait(60) == 0
        err = monitor.stderr.read()
    finally:
        if monitor.poll() is None:
            monitor.kill()
        if client is not None:
            client.stop = True
            client.join(5)
    assert f"Foxglove live view at ws://127.0.0.1:{port}" in err
    states = [m for m in client.messages if m[0] == JOINT_STATES_TOPIC]
    assert len(states) > 100, len(states)
