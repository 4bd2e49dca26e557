"""Issue 13: every mission recorded (MCAP, Foxglove schemas), downloaded, exported as a ROS 2 bag,
served live over the Foxglove WebSocket protocol, readable after a SIGKILL; simulate --record.

The integration tests start the real sim_robot and the real service (tests/support/stack.py)
and read every file back with the ``mcap`` library (and the bag with ``rosbags``).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from service.recording.reader import read_mcap
from tests.support.procs import free_port, python_env, wait_for
from tests.support.stack import START, sim_and_service, wait_terminal

pytestmark = pytest.mark.integration

ODOM_HZ = 50.0
CONTROL_HZ = 50.0
WORLD = {"name": "one-disc", "bounds": {"xmin": -500, "ymin": -500, "xmax": 2000, "ymax": 2000},
         "obstacles": [{"id": "disc", "kind": "circle", "center": [600, 450], "radius": 120},
                       {"id": "box", "kind": "polygon", "points": [[1100, 0], [1300, 0], [1300, 200], [1100, 200]]}]}
GOAL = (1000.0, 900.0)

JSON_TOPICS = {"/odom": "khepera.Odometry", "/sim/truth": "khepera.SimTruth", "/cmd/wheels": "khepera.WheelCommand",
               "/control/telemetry": "khepera.ControlTelemetry", "/mission/state": "khepera.Mission",
               "/mission/path": "khepera.Path", "/map": "khepera.Map", "/sensors/proximity": "khepera.Proximity",
               "/sensors/ultrasonic": "khepera.Ultrasonic", "/perception/obstacles": "khepera.PerceivedObstacles",
               "/sim/world": "khepera.SimWorld", "/sim/contact": "khepera.SimContact"}
FOXGLOVE_TOPICS = {"/tf": "foxglove.FrameTransforms", "/pose": "foxglove.PoseInFrame",
                   "/sim/truth_pose": "foxglove.PoseInFrame", "/scene/map": "foxglove.SceneUpdate",
                   "/scene/path": "foxglove.SceneUpdate", "/scene/robot": "foxglove.SceneUpdate",
                   "/scene/perception": "foxglove.SceneUpdate", "/scene/movers": "foxglove.SceneUpdate",
                   "/mission/log": "foxglove.Log"}


# -- a minimal protobuf wire-format reader (to check the Foxglove messages' values independently) ----
def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, i


def pb_fields(buf: bytes) -> dict[int, list]:
    """field number -> values (ints, floats for fixed64 doubles, bytes for length-delimited)."""
    out: dict[int, list] = {}
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(buf, i)
        elif wt == 1:
            v = struct.unpack_from("<d", buf, i)[0]
            i += 8
        elif wt == 2:
            n, i = _varint(buf, i)
            v = buf[i:i + n]
            i += n
        elif wt == 5:
            v = struct.unpack_from("<f", buf, i)[0]
            i += 4
        else:  # pragma: no cover
            raise ValueError(f"wire type {wt}")
        out.setdefault(num, []).append(v)
    return out


def tf_translation(data: bytes) -> tuple[str, str, float, float, float, float]:
    """(parent, child, x, y, qz, qw) of the first transform of a foxglove.FrameTransforms."""
    tf = pb_fields(pb_fields(data)[1][0])  # FrameTransforms.transforms[0]
    parent, child = tf[2][0].decode(), tf[3][0].decode()
    tr = pb_fields(tf[4][0])
    rot = pb_fields(tf[5][0])
    return parent, child, tr.get(1, [0.0])[0], tr.get(2, [0.0])[0], rot.get(3, [0.0])[0], rot.get(4, [0.0])[0]


# -- the shared stack: one real mission, recorded ----------------------------------------------------------
@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rec")
    ws_port = free_port()
    rec_dir = tmp / "recordings"
    with sim_and_service(tmp, sim_args=["--rate", str(ODOM_HZ)],
                         service_args=["--control-hz", str(CONTROL_HZ), "--recording-dir", str(rec_dir),
                                       "--foxglove-port", str(ws_port)]) as s:
        s.set_sim_pose(START)
        odom = s.collector("odom")
        r = s.client.post("/missions", json={"map": WORLD, "goal": {"x": GOAL[0], "y": GOAL[1]}, "speed_mm_s": 300})
        assert r.status_code == 201, r.text
        mid = r.json()["id"]
        doc = wait_terminal(s.client, mid, 60.0)
        assert doc["state"] == "succeeded", doc
        out = tmp / "download.mcap"
        assert wait_for(lambda: s.client.get(f"/missions/{mid}/recording").status_code == 200, 5.0, 0.1)
        r = s.client.get(f"/missions/{mid}/recording")
        out.write_bytes(r.content)
        yield {"stack": s, "mid": mid, "doc": doc, "file": out, "rec_dir": rec_dir, "ws_port": ws_port,
               "odom": odom, "tmp": tmp, "headers": r.headers}


def test_recording_has_every_channel_with_its_schema(recorded):
    rec = read_mcap(recorded["file"])
    assert rec.complete and rec.error is None
    # a channel is in the file once something was logged on it: nothing perceives in this
    # mission (the service publishes no perception here) and nothing is touched
    sometimes = {"/perception/obstacles", "/scene/perception", "/sim/contact"}
    for topic, name in JSON_TOPICS.items():
        assert topic in sometimes or rec.channels[topic] == ("json", name, "jsonschema"), topic
    for topic, name in FOXGLOVE_TOPICS.items():
        assert topic in sometimes or rec.channels[topic] == ("protobuf", name, "protobuf"), topic
    assert rec.metadata["khepera-nav"]["mission_id"] == recorded["mid"]
    assert rec.metadata["khepera-nav-recorder"]["dropped"] == "0"
    assert recorded["headers"]["content-type"] == "application/octet-stream"
    # the file in the recording directory is the one served
    assert (recorded["rec_dir"] / f"{recorded['mid']}.mcap").read_bytes() == recorded["file"].read_bytes()


@pytest.mark.serial
def test_message_counts_match_the_mission_rates(recorded):
    rec = read_mcap(recorded["file"])
    odom = rec.json("/odom")
    span = (odom[-1][0] - odom[0][0]) / 1e9
    assert span > 3.0
    # the robot numbers its odometry samples: what it published while the mission was recorded is
    # the seq range; the recording holds them (within 5 %), and the robot's rate was the nominal
    # one (within 10 %: a loaded 2-core machine delays the simulator's own 50 Hz loop now and then)
    published = odom[-1][1]["seq"] - odom[0][1]["seq"] + 1
    assert abs(published - (ODOM_HZ * span + 1)) <= 0.10 * (ODOM_HZ * span + 1), (published, span)
    for topic in ("/odom", "/tf", "/pose", "/sim/truth"):
        assert abs(rec.count(topic) - published) <= 0.05 * published, (topic, rec.count(topic), published)
    tel = rec.json("/control/telemetry")
    tspan = (tel[-1][0] - tel[0][0]) / 1e9
    for topic in ("/control/telemetry", "/cmd/wheels"):
        expected = CONTROL_HZ * tspan + 1
        assert abs(rec.count(topic) - expected) <= 0.05 * expected, (topic, rec.count(topic), expected)
    # the odometry samples in the file are in order, each once, and every sample an independent
    # subscriber (the test's own Zenoh session) received in that time is there (up to 2 %: the
    # service's Zenoh link may lose one now and then under load, the observer's another)
    seqs = [d["seq"] for _, d in odom]
    assert seqs == sorted(set(seqs))
    seen = {d["seq"] for d in recorded["odom"].docs() if seqs[0] <= d["seq"] <= seqs[-1]}
    assert len(seen - set(seqs)) <= 0.02 * len(seen), sorted(seen - set(seqs))
    # the sensors and the simulator's world truth are on the same timeline: ultrasonic at the
    # simulator's 10 Hz, the world at 20 Hz or more (docs/simulator.md)
    us = rec.json("/sensors/ultrasonic")
    us_span = (us[-1][0] - us[0][0]) / 1e9
    assert abs(len(us) - (10.0 * us_span + 1)) <= 0.1 * (10.0 * us_span + 1), (len(us), us_span)
    assert all(len(d["ranges_mm"]) == 5 for _, d in us)
    world = rec.json("/sim/world")
    assert len(world) >= 20.0 * (world[-1][0] - world[0][0]) / 1e9
    assert rec.count("/scene/movers") == len(world)
    # one Path document and one Map document (mm, as sent), the scene repeated every second
    assert rec.count("/mission/path") == 1 and rec.count("/map") == 1
    assert rec.json("/map")[0][1]["obstacles"][0]["radius"] == 120
    assert rec.count("/scene/map") >= span - 1


def test_first_and_last_pose_are_the_missions_start_and_final_pose(recorded):
    rec = read_mcap(recorded["file"])
    doc = recorded["doc"]
    odom = rec.json("/odom")
    first, last = odom[0][1], odom[-1][1]
    start, final = doc["start"], doc["result"]["final_pose"]
    assert math.hypot(first["x"] - start["x"], first["y"] - start["y"]) < 1.0
    assert abs(first["theta"] - start["theta"]) < 1e-3
    assert math.hypot(last["x"] - final["x"], last["y"] - final["y"]) < 1.0
    assert abs(last["theta"] - final["theta"]) < 1e-3
    # /tf carries the same poses in metres, world -> base_link, the heading as a yaw quaternion
    tfs = sorted(rec.messages["/tf"])
    for (_, data), (_, od) in ((tfs[0], odom[0]), (tfs[-1], odom[-1])):
        parent, child, x, y, qz, qw = tf_translation(data)
        assert (parent, child) == ("world", "base_link")
        assert x == pytest.approx(od["x"] / 1000.0, abs=1e-9) and y == pytest.approx(od["y"] / 1000.0, abs=1e-9)
        assert 2 * math.atan2(qz, qw) == pytest.approx(od["theta"], abs=1e-9)
    # the timeline: log times in order of the mission (state changes bracket the motion)
    states = [d["state"] for _, d in rec.json("/mission/state")]
    assert states[0] == "queued" and states[-1] == "succeeded"
    changes = [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]
    assert changes == ["queued", "planning", "running", "succeeded"]
    logs = [pb_fields(d)[3][0].decode() for _, d in sorted(rec.messages["/mission/log"])]
    assert len(logs) == 4 and "running -> succeeded" in logs[-1]


def test_mission_record_command_and_404s(recorded):
    s, mid, tmp = recorded["stack"], recorded["mid"], recorded["tmp"]
    out = tmp / "cli" / "m.mcap"
    res = subprocess.run([sys.executable, "-m", "nav", "mission", "record", mid, "-o", str(out), "--url", s.url],
                         capture_output=True, text=True, env=python_env(), timeout=60)
    assert res.returncode == 0, res.stderr
    assert out.read_bytes() == recorded["file"].read_bytes()
    r = s.client.get("/missions/m-0000000000000000/recording")
    assert r.status_code == 404 and r.json()["detail"]["code"] == "mission_not_found"
    res = subprocess.run([sys.executable, "-m", "nav", "mission", "record", "m-0000000000000000", "-o",
                          str(tmp / "x.mcap"), "--url", s.url], capture_output=True, text=True, env=python_env(),
                         timeout=60)
    assert res.returncode == 2 and "mission_not_found" in res.stderr and not (tmp / "x.mcap").exists()


def test_ros2_bag_export_converts_to_metres_and_seconds(recorded):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    s, mid, tmp = recorded["stack"], recorded["mid"], recorded["tmp"]
    bag = tmp / "bag"
    res = subprocess.run([sys.executable, "-m", "nav", "mission", "export", mid, "--ros2", str(bag), "--url", s.url],
                         capture_output=True, text=True, env=python_env(), timeout=120)
    assert res.returncode == 0, res.stderr
    rec = read_mcap(recorded["file"])
    odom = rec.json("/odom")
    cmds = rec.json("/cmd/wheels")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    got: dict[str, list] = {}
    with Reader(bag) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, t, raw in reader.messages():
            got.setdefault(conn.topic, []).append((t, ts.deserialize_cdr(raw, conn.msgtype)))
    assert types["/odom"] == "nav_msgs/msg/Odometry" and types["/cmd_vel"] == "geometry_msgs/msg/Twist"
    assert types["/path"] == "nav_msgs/msg/Path" and types["/obstacles"] == "visualization_msgs/msg/MarkerArray"
    assert types["/tf"] == "tf2_msgs/msg/TFMessage" and types["/ir/range_3"] == "sensor_msgs/msg/Range"
    assert len(got["/odom"]) == len(odom) and len(got["/cmd_vel"]) == len(cmds)
    for (t, m), (t0, d) in zip(got["/odom"], odom):
        assert t == t0
        assert m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 == pytest.approx(t0 / 1e9, abs=1e-6)
        assert m.header.frame_id == "world" and m.child_frame_id == "base_link"
        assert m.pose.pose.position.x == pytest.approx(d["x"] / 1000.0, abs=1e-9)
        assert m.pose.pose.position.y == pytest.approx(d["y"] / 1000.0, abs=1e-9)
        assert 2 * math.atan2(m.pose.pose.orientation.z, m.pose.pose.orientation.w) == pytest.approx(d["theta"], abs=1e-9)
        assert m.twist.twist.linear.x == pytest.approx(d["v"] / 1000.0, abs=1e-9)
        assert m.twist.twist.angular.z == pytest.approx(d["w"], abs=1e-9)
    moving = [(m, d) for (_, m), (_, d) in zip(got["/cmd_vel"], cmds) if abs(d["v"]) > 50]
    assert moving
    for m, d in moving:
        assert m.linear.x == pytest.approx(d["v"] / 1000.0) and m.angular.z == pytest.approx(d["w"])
        assert m.linear.x < 1.0  # m/s: the robot never exceeds 1 m/s
    path = got["/path"][0][1]
    poly = rec.json("/mission/path")[0][1]["polyline"]
    assert len(path.poses) == len(poly)
    assert path.poses[-1].pose.position.x == pytest.approx(poly[-1][0] / 1000.0)
    markers = got["/obstacles"][0][1].markers
    disc = next(mk for mk in markers if mk.ns == "obstacles" and mk.type == mk.CYLINDER)
    assert disc.scale.x == pytest.approx(0.240) and disc.pose.position.x == pytest.approx(0.600)
    box = next(mk for mk in markers if mk.ns == "obstacles" and mk.type == mk.LINE_STRIP)
    assert [(p.x, p.y) for p in box.points][:2] == [(pytest.approx(1.1), 0.0), (pytest.approx(1.3), 0.0)]
    tf = got["/tf"][-1][1].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("world", "base_link")
    assert tf.transform.translation.x == pytest.approx(odom[-1][1]["x"] / 1000.0)
    rng = got["/ir/range_3"][0][1]
    assert rng.radiation_type == rng.INFRARED and rng.max_range == pytest.approx(0.12)
    # ultrasonic: mm -> m, null (nothing within 250..2500 mm) -> +inf (REP 117)
    us = rec.json("/sensors/ultrasonic")
    assert types["/us/range_2"] == "sensor_msgs/msg/Range" and len(got["/us/range_2"]) == len(us)
    for (_, m), (_, d) in zip(got["/us/range_2"], us):
        r = d["ranges_mm"][2]
        assert m.radiation_type == m.ULTRASOUND and (m.min_range, m.max_range) == (pytest.approx(0.25), pytest.approx(2.5))
        assert m.range == (math.inf if r is None else pytest.approx(r / 1000.0))
        assert m.header.frame_id == "us_2"
    static = {t.child_frame_id for t in got["/tf_static"][0][1].transforms}
    assert {"ir_0", "us_0", "us_4"} <= static
    # the same bag from the file (--mcap)
    bag2 = tmp / "bag2"
    res = subprocess.run([sys.executable, "-m", "nav", "mission", "export", "--mcap", str(recorded["file"]),
                          "--ros2", str(bag2)], capture_output=True, text=True, env=python_env(), timeout=120)
    assert res.returncode == 0, res.stderr
    with Reader(bag2) as reader:
        assert {c.topic: c.msgcount for c in reader.connections}["/odom"] == len(odom)


@pytest.mark.serial
def test_live_foxglove_websocket_streams_odometry_at_its_rate(recorded):
    import websockets

    port = recorded["ws_port"]

    async def client() -> tuple[list[str], int, float, dict]:
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                      open_timeout=10) as ws:
            channels: dict[str, dict] = {}
            deadline = time.monotonic() + 10
            while "/odom" not in channels and time.monotonic() < deadline:
                msg = await asyncio.wait_for(ws.recv(), 10)
                if isinstance(msg, str):
                    doc = json.loads(msg)
                    if doc.get("op") == "advertise":
                        channels.update({c["topic"]: c for c in doc["channels"]})
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channels["/odom"]["id"]}]}))
            n, t_first, t_last, last = 0, None, None, None
            end = time.monotonic() + 4.0
            while time.monotonic() < end:
                msg = await asyncio.wait_for(ws.recv(), 5)
                if isinstance(msg, bytes) and msg[0] == 0x01:  # MessageData
                    sub_id, log_time = struct.unpack_from("<IQ", msg, 1)
                    assert sub_id == 7
                    last = json.loads(msg[13:])
                    t_first = t_first or log_time
                    t_last = log_time
                    n += 1
            return sorted(channels), n, (t_last - t_first) / 1e9, last

    topics, n, span, last = asyncio.run(client())
    assert set(JSON_TOPICS) | set(FOXGLOVE_TOPICS) <= set(topics)
    assert span > 3.0
    expected = ODOM_HZ * span + 1
    assert abs(n - expected) <= 0.05 * expected, (n, expected)
    assert {"x", "y", "theta", "seq", "stamp"} <= set(last)


def test_sigkilled_service_leaves_a_readable_recording(tmp_path):
    rec_dir = tmp_path / "recordings"
    with sim_and_service(tmp_path, service_args=["--recording-dir", str(rec_dir)]) as s:
        s.set_sim_pose(START)
        r = s.client.post("/missions", json={"map": {"name": "open", "obstacles": []},
                                             "goal": {"x": 3000, "y": 3000}, "speed_mm_s": 200})
        mid = r.json()["id"]
        assert wait_for(lambda: s.client.get(f"/missions/{mid}").json()["state"] == "running", 10.0, 0.05)
        time.sleep(3.0)
        killed_at = time.time()
        os.kill(s.service.pid, signal.SIGKILL)
        s.service.wait(5.0)
    path = rec_dir / f"{mid}.mcap"
    rec = read_mcap(path)
    assert not rec.complete  # no footer: the service never closed it
    odom = rec.json("/odom")
    assert len(odom) > 100
    # everything up to the last flush (every 0.5 s) is there
    assert killed_at - odom[-1][0] / 1e9 < 1.5, killed_at - odom[-1][0] / 1e9
    assert rec.count("/control/telemetry") > 100 and rec.count("/mission/path") == 1
    assert [d["state"] for _, d in rec.json("/mission/state")][-1] == "running"


def test_simulate_record_writes_the_same_channels_on_the_sim_clock(tmp_path):
    world = tmp_path / "map.json"
    world.write_text(json.dumps(WORLD))
    out = tmp_path / "sim.mcap"
    res = subprocess.run([sys.executable, "-m", "nav", "simulate", "--map", str(world), "--start", "200,0,0.785",
                          "--goal", f"{GOAL[0]},{GOAL[1]}", "--json", "--record", str(out)],
                         capture_output=True, text=True, env=python_env(), timeout=120)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    rec = read_mcap(out)
    assert rec.complete
    for topic in ("/odom", "/tf", "/pose", "/cmd/wheels", "/control/telemetry", "/mission/state", "/mission/path",
                  "/map", "/scene/map", "/scene/path", "/scene/robot", "/mission/log"):
        assert rec.channels[topic] == recorded_schema(topic), topic
    odom = rec.json("/odom")
    assert len(odom) == round(summary["time_s"] * 50) + 1  # one sample a control tick (50 Hz)
    assert odom[0][0] == 0 and odom[-1][0] == round(summary["time_s"] * 1e9)  # simulated clock
    assert (odom[0][1]["x"], odom[0][1]["y"]) == (200.0, 0.0)
    last = odom[-1][1]
    assert math.hypot(last["x"] - GOAL[0], last["y"] - GOAL[1]) == pytest.approx(summary["final_error_mm"], abs=1e-3)
    assert [d["state"] for _, d in rec.json("/mission/state")] == ["running", "succeeded"]


def recorded_schema(topic: str) -> tuple[str, str, str]:
    if topic in JSON_TOPICS:
        return "json", JSON_TOPICS[topic], "jsonschema"
    return "protobuf", FOXGLOVE_TOPICS[topic], "protobuf"


def test_busy_foxglove_port_is_a_one_line_error(tmp_path):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        res = subprocess.run([sys.executable, "-m", "service", "--port", "0", "--listen", "tcp/127.0.0.1:0",
                              "--db", str(tmp_path / "k.db"), "--foxglove-port", str(port)],
                             capture_output=True, text=True, env=python_env(), timeout=60)
    assert res.returncode == 1
    assert res.stderr.strip().count("\n") == 0 and "--foxglove-port" in res.stderr, res.stderr


# -- units without processes -------------------------------------------------------------------------------
def test_retention_keeps_the_newest_n_and_bounds_the_size(tmp_path):
    from service.recording.recorder import apply_retention

    for k in range(6):
        p = tmp_path / f"m-{k}.mcap"
        p.write_bytes(b"x" * 1000)
        os.utime(p, (1000 + k, 1000 + k))
    deleted = apply_retention(tmp_path, keep=4, max_bytes=10**6)
    assert sorted(p.name for p in deleted) == ["m-0.mcap", "m-1.mcap"]
    deleted = apply_retention(tmp_path, keep=4, max_bytes=2500)
    assert sorted(p.name for p in tmp_path.glob("*.mcap")) == ["m-4.mcap", "m-5.mcap"]
    deleted = apply_retention(tmp_path, keep=4, max_bytes=10)  # the newest one always stays
    assert [p.name for p in tmp_path.glob("*.mcap")] == ["m-5.mcap"]


def test_a_full_queue_drops_and_counts_never_blocks():
    from service.recording.recorder import Recorder

    rec = Recorder(None, queue_size=10)  # not started: nothing drains the queue
    t0 = time.perf_counter()
    for k in range(1000):
        rec.telemetry({"k": k})
    assert time.perf_counter() - t0 < 0.5
    assert rec.enqueued == 10 and rec.dropped == 990


def test_no_record_answers_recording_not_found(tmp_path):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings
    from service.testing import KinematicRobot

    robot = KinematicRobot(pose=START)
    try:
        app = create_app(Settings(db=str(tmp_path / "k.db"), record=False), backend=robot, zenoh_enabled=False)
        with TestClient(app) as c:
            assert wait_for(lambda: c.get("/health").json()["robot_connected"], 5.0)
            mid = c.post("/missions", json={"map": {"name": "e", "obstacles": []}, "goal": {"x": 400, "y": 200}}).json()["id"]
            r = c.get(f"/missions/{mid}/recording")
            assert r.status_code == 404
            assert r.json()["detail"]["code"] == "recording_not_found"
            assert "--no-record" in r.json()["detail"]["message"]
            assert not list(tmp_path.glob("**/*.mcap"))
    finally:
        robot.close()


def test_shipped_foxglove_layout_is_the_generated_one_and_names_recorded_topics():
    import re

    from service.recording.channels import TOPICS
    from service.recording.layout import build_layout

    shipped = json.loads((Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json").read_text())
    assert shipped == json.loads(build_layout())
    text = json.dumps(shipped)
    used = set(re.findall(r'"(/[a-z_/]+)(?:\.[a-z_0-9]+)?"', text))
    assert used and used <= set(TOPICS), used - set(TOPICS)


def test_render_draws_a_recording(tmp_path):
    from service.recording.offline import write_simulation
    from service.recording.render import render_recording

    out = tmp_path / "r.mcap"
    write_simulation(out, WORLD, {"planner": "x", "status": "ok", "polyline": [[0, 0], [1000, 1000]]}, None)
    png = render_recording(out, tmp_path / "r.png")
    assert Path(png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_perception_and_contacts_become_channels_and_ros2_markers(tmp_path):
    """The dynamic-world channels written from documents (as the recorder's writer thread does):
    the sensed obstacles go to /scene/perception (not the map's), a contact to /sim/contact, and
    the ROS 2 export draws the sensed ones as markers in metres."""
    import foxglove

    from service.recording.channels import RecordingChannels
    from service.recording.ros2 import export_ros2

    out = tmp_path / "p.mcap"
    with foxglove.open_mcap(str(out), allow_overwrite=True, context=(ctx := foxglove.Context())):
        ch = RecordingChannels(ctx)
        doc = {"stamp": 10.0, "obstacles": [
            {"id": "1", "kind": "circle", "center": [100, 200], "radius": 50, "velocity": None, "source": "map",
             "last_seen": 10.0},
            {"id": "s1", "kind": "circle", "center": [1500, -500], "radius": 80, "velocity": [100, 0],
             "source": "sensed", "last_seen": 9.9},
            {"id": "bad", "kind": "circle", "center": "nowhere", "radius": 80, "source": "sensed"}]}
        ch.log_perception(doc, 10_000_000_000)
        ch.log_sim_contact({"stamp": 10.5, "with": "box", "robot": {"x": 0, "y": 0, "theta": 0},
                            "robot_speed_toward_mm_s": 120.0}, 10_500_000_000)
        ch.log_odom({"stamp": 10.0, "seq": 1, "x": 0.0, "y": 0.0, "theta": 0.0, "v": 0.0, "w": 0.0, "vl": 0.0,
                     "vr": 0.0}, 10_000_000_000)
    rec = read_mcap(out)
    assert rec.count("/perception/obstacles") == 1 and rec.count("/scene/perception") == 1
    assert rec.json("/sim/contact")[0][1]["with"] == "box"
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    counts = export_ros2(out, tmp_path / "bag")
    assert counts["/perception/markers"] == 1
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(tmp_path / "bag") as reader:
        msgs = [ts.deserialize_cdr(raw, c.msgtype) for c, _, raw in reader.messages() if c.topic == "/perception/markers"]
    (mk,) = msgs[0].markers  # only the well-formed sensed obstacle
    assert mk.ns == "sensed" and mk.pose.position.x == pytest.approx(1.5) and mk.scale.x == pytest.approx(0.16)
