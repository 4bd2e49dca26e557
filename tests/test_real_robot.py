"""The physical robot's two links end to end, with real processes (issue 11):

- our agent: the real ``khepera-agent`` binary (agent/, built with the sanitizers against the
  fake motor board) driven by the service (``--hal khepera4 --robot-url tcp://...``): a Table 1
  mission succeeds and the fake board's truth ends within the tolerance of the goal, with the
  agent serving revision 2 (streamed odometry, the default) and revision 1 (``--protocol 1``,
  detected by the backend, polled, no ultrasonic); then the service SIGKILLed mid-mission: the
  agent's deadman stops the wheels (the board's truth);
- K-Team's stock dialect: ``sim_robot --protocol kh4server`` driven by the service
  (``--robot-url kh4server+tcp://... --accept-no-deadman``): the same mission, judged by the
  simulator's truth; without ``--accept-no-deadman`` the service refuses to start (exit 2).
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest

from tests.support.procs import ROOT, JsonCollector, free_port, python_env, query_json, start_sim_robot, wait_for, zenoh_session
from tests.test_agent import agent_bin, run_agent  # noqa: F401 - agent_bin is a fixture
from tests.support.stack import START, scenario, start_service, wait_connected, wait_terminal

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

GOAL = {"x": 3000, "y": 3000}  # Table 1's goal
POSE = ",".join(repr(v) for v in START)


def _alone() -> list[str]:
    """Zenoh connect endpoint (a free port: nobody) and a prefix of its own, so that the service
    driving the agent talks to no other test's Zenoh peers."""
    return [f"tcp/127.0.0.1:{free_port()}"]


def _prefix() -> list[str]:
    return ["--prefix", f"rr{free_port()}"]


@contextlib.contextmanager
def _agent_at_start(agent_bin, tmp_path, *args):  # noqa: F811
    import tests.test_agent as ta

    world = f"pose {START[0]} {START[1]} {START[2]!r}\nground 900\n"
    old, ta.WORLD = ta.WORLD, world
    try:
        with run_agent(agent_bin, tmp_path, *args) as agent:
            yield agent
    finally:
        ta.WORLD = old


def _mission(client, speed=500.0):
    sc = scenario("table-1")
    r = client.post("/missions", json={"map": sc["map"], "goal": GOAL, "speed_mm_s": speed})
    assert r.status_code == 201, r.text
    return r.json()["id"]


@pytest.mark.serial  # it times the wheels stopping after the service is SIGKILLed (within 300 ms)
@pytest.mark.parametrize("revision", [2, 1])
def test_service_drives_table1_through_the_real_agent(agent_bin, tmp_path, revision):  # noqa: F811
    """The same ``tcp://`` URL for both: the backend tells the revisions apart by the hello."""
    prefix = _prefix()
    with _agent_at_start(agent_bin, tmp_path, *(["--protocol", "1"] if revision == 1 else [])) as agent, \
            start_service(str(tmp_path / "a.db"), _alone(), [*prefix, "--hal", "khepera4", "--robot-url",
                                                        f"tcp://127.0.0.1:{agent.port}", "--initial-pose",
                                                        POSE]) as (service, url, zport), \
            httpx.Client(base_url=url, timeout=10.0) as client, zenoh_session(zport) as session, \
            JsonCollector(session, f"{prefix[1]}/sensors/ultrasonic") as us, \
            JsonCollector(session, f"{prefix[1]}/sensors/proximity") as prox:
        robot = wait_connected(client)
        backend = robot["backend"]
        assert backend["dialect"] == "agent" and backend["deadman"] is True and backend["warning"] is None
        assert backend["agent"]["protocol"] == revision and backend["streaming"] is (revision == 2)
        assert backend["agent"]["deadman_ms"] == (250 if revision == 2 else None)  # revision 1 has no hello
        assert wait_for(lambda: client.get("/robot").json()["backend"]["proximity"] is not None, 3.0)
        if revision == 2:
            assert wait_for(lambda: client.get("/robot").json()["backend"]["ultrasonic_mm"] is not None, 3.0)
        b = client.get("/robot").json()["backend"]
        assert len(b["proximity"]) == 8 and b["ground"] == ([900, 900, 900, 900] if revision == 2 else None), b
        assert b["battery"]["voltage_mv"] == 7603
        # the service publishes the agent's readings on the simulator's keys and payloads
        # (revision 1 has no ultrasonic: the HAL's reading stays empty, nothing is published)
        assert prox.wait_count(2, 5.0)
        p = prox.latest()
        assert len(p["values"]) == 8 and p["stamp"] > 0
        if revision == 2:
            assert us.wait_count(2, 5.0)
            u = us.latest()
            assert len(u["ranges_mm"]) == 5 and u["seq"] >= 2
        doc = wait_terminal(client, _mission(client), 90)
        assert doc["state"] == "succeeded", (doc["error"], doc["result"])
        truth = agent.truth()
        miss = math.hypot(truth["x"] - GOAL["x"], truth["y"] - GOAL["y"])
        assert miss < doc["tolerance_mm"] + 5.0, (truth, doc["result"])
        assert truth["vl"] == 0 and truth["vr"] == 0
        if revision == 1:
            assert b["ultrasonic_mm"] is None and us.docs() == [], us.docs()[:1]
            assert client.get("/robot").json()["backend"]["stream_lines"] == 0
        print(f"\nreal agent (revision {revision}) table-1: {doc['result']['time_s']:.2f} s, final error "
              f"{doc['result']['final_error_mm']:.2f} mm (odometry), {miss:.2f} mm (board truth)")

        # then the service is SIGKILLed in the middle of a mission (back to the start): the kernel
        # closes its connection and the agent stops the wheels at once (rule 2), within 300 ms
        r = client.post("/missions", json={"map": scenario("table-1")["map"], "goal": {"x": 2000, "y": 1500},
                                           "speed_mm_s": 500})
        assert r.status_code == 201, r.text
        wait_terminal(client, r.json()["id"], 20, states=("running",))
        assert wait_for(lambda: agent.truth()["vl"] != 0 and agent.truth()["vr"] != 0, 5.0)
        os.killpg(service.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        assert wait_for(lambda: agent.truth()["vl"] == 0 and agent.truth()["vr"] == 0, 2.0, interval=0.002)
        stopped_after = time.monotonic() - t_kill
        service.wait(5)
        assert stopped_after < 0.3, stopped_after
        print(f"real agent (revision {revision}): wheels stopped {stopped_after * 1000:.1f} ms after the service "
              "was SIGKILLed")
        assert agent.logged("owner", "gone")


@contextlib.contextmanager
def _kh4server_setup(tmp_path, extra=()):
    sim_zenoh, port = free_port(), free_port()
    with contextlib.ExitStack() as es:
        es.enter_context(start_sim_robot(sim_zenoh, ["--pose", ",".join(map(str, START)), "--protocol-port",
                                                     str(port), "--protocol", "kh4server", "--no-zenoh-sensors"]))
        _, url, zport = es.enter_context(start_service(
            str(tmp_path / "s.db"), [f"tcp/127.0.0.1:{sim_zenoh}"],
            ["--hal", "khepera4", "--robot-url", f"kh4server+tcp://127.0.0.1:{port}", "--initial-pose", POSE,
             *extra]))
        client = es.enter_context(httpx.Client(base_url=url, timeout=10.0))
        session = es.enter_context(zenoh_session([sim_zenoh, zport]))
        yield client, session, port


def test_stock_kh4server_dialect_drives_table1(tmp_path):
    with _kh4server_setup(tmp_path, ["--accept-no-deadman"]) as (client, session, _port):
        robot = wait_connected(client)
        b = robot["backend"]
        assert b["dialect"] == "kh4server" and b["deadman"] is False and "no deadman" in b["warning"]
        assert b["transport"].startswith("kh4server+tcp://")
        assert b["agent"]["firmware_version"] == "E" and "protocol" not in b["agent"]
        doc = wait_terminal(client, _mission(client), 90)
        assert doc["state"] == "succeeded", (doc["error"], doc["result"])
        truth = query_json(session, "khepera/sim/pose")
        miss = math.hypot(truth["x"] - GOAL["x"], truth["y"] - GOAL["y"])
        assert miss < doc["tolerance_mm"] + 5.0, (truth, doc["result"])
        print(f"\nkh4server table-1: {doc['result']['time_s']:.2f} s, {miss:.2f} mm from the goal (sim truth)")


def test_the_service_refuses_kh4server_over_tcp_without_accept_no_deadman(tmp_path):
    port = free_port()
    cmd = [sys.executable, "-m", "service", "--port", str(free_port()), "--db", str(tmp_path / "r.db"),
           "--hal", "khepera4", "--robot-url", f"kh4server+tcp://127.0.0.1:{port}"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=python_env(), cwd=str(ROOT))
    assert res.returncode == 2, res
    assert "NO DEADMAN" in res.stderr and "--accept-no-deadman" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr
    # the same from the environment: refused without the variable, accepted with it
    from service.settings import Settings

    with pytest.raises(ValueError, match="NO DEADMAN"):
        Settings(hal="khepera4", robot_url=f"kh4server+tcp://127.0.0.1:{port}")
    env = {**os.environ, "KHEPERA_ACCEPT_NO_DEADMAN": "1"}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(os, "environ", env)
        s = Settings(hal="khepera4", robot_url=f"kh4server+tcp://127.0.0.1:{port}")
    assert s.accept_no_deadman is True
    # over USB serial the link cannot outlive the cable: no flag needed (the warning stays)
    assert Settings(hal="khepera4", robot_url="kh4server+serial:///dev/ttyUSB0").accept_no_deadman is False


@pytest.mark.parametrize("query,stream", [("?stream=0", False), ("", True)])
def test_backend_drives_the_real_agent_polled_and_streaming(agent_bin, tmp_path, query, stream):  # noqa: F811
    """The khepera4 backend alone against the real agent: 500 mm straight, odometry within 1 %
    of the fake board's truth, polled (``?stream=0``) and with the agent's streaming mode (the
    default)."""
    from hal.base import WheelCommand
    from hal.khepera4 import Khepera4Backend

    with run_agent(agent_bin, tmp_path) as agent:
        t0 = agent.truth()
        b = Khepera4Backend(f"tcp://127.0.0.1:{agent.port}{query}", initial_pose=(0, 0, 0))
        try:
            b.connect()
            b.activate()
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline and (b.read() is None or b.read().x < 500.0):
                b.write(WheelCommand(600.0, 600.0))
                time.sleep(0.02)
            for _ in range(20):
                b.write(WheelCommand(0.0, 0.0))
                time.sleep(0.02)
            s = b.read()
            d = b.info().detail
        finally:
            b.close()
        t1 = agent.truth()
    driven = math.hypot(t1["x"] - t0["x"], t1["y"] - t0["y"])
    assert driven >= 500.0 and s.x == pytest.approx(driven, rel=0.01), (s, driven)
    assert d["streaming"] is stream and (d["stream_lines"] > 20) is stream and d["garbled"] == 0
