"""End to end through the real robot's backend: the service with ``--hal khepera4`` drives
sim_robot through its agent line protocol (``--protocol-port``), not through Zenoh. sim_robot's
own Zenoh keys are moved to another prefix, so everything an observer sees on ``khepera/odom``
comes from the service's khepera4 backend (CONTRACT: published whichever backend drives)."""

from __future__ import annotations

import contextlib
import math
import time

import httpx
import pytest

from nav.world import Map
from tests.procs import JsonCollector, free_port, start_sim_robot, zenoh_session
from tests.test_service_support import START, odom_clearance, scenario, start_service, wait_connected, wait_terminal

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def test_mission_through_the_khepera4_backend(tmp_path):
    sim_zenoh, agent_port = free_port(), free_port()
    pose = ",".join(map(str, START))
    with contextlib.ExitStack() as es:
        es.enter_context(start_sim_robot(sim_zenoh, ["--pose", pose, "--protocol-port", str(agent_port),
                                                     "--prefix", "simk"]))
        _, url, zport = es.enter_context(start_service(
            str(tmp_path / "k4.db"), [f"tcp/127.0.0.1:{sim_zenoh}"],
            ["--hal", "khepera4", "--robot-url", f"tcp://127.0.0.1:{agent_port}", "--initial-pose", pose]))
        client = es.enter_context(httpx.Client(base_url=url, timeout=10.0))
        session = es.enter_context(zenoh_session(zport))
        odom = es.enter_context(JsonCollector(session, "khepera/odom"))
        robot = wait_connected(client)
        assert robot["hal"] == "khepera4" and robot["backend"]["transport"].endswith(str(agent_port))
        assert odom.wait_count(5, 5.0)
        first = odom.latest()
        assert math.hypot(first["x"] - START[0], first["y"] - START[1]) < 1.0

        sc = scenario("table-1")
        t0 = time.monotonic()
        r = client.post("/missions", json={"map": sc["map"], "goal": {"x": 3000, "y": 3000}, "speed_mm_s": 500})
        assert r.status_code == 201, r.text
        doc = wait_terminal(client, r.json()["id"], 60)
        assert doc["state"] == "succeeded", (doc["error"], doc["result"])
        assert doc["result"]["final_error_mm"] < 20 and doc["result"]["min_clearance_mm"] >= 0
        driven = odom.docs(since=t0)
        assert len(driven) > 40 * doc["result"]["time_s"]
        assert odom_clearance(Map.from_dict(sc["map"]), driven) >= 0
        last = odom.latest()
        assert math.hypot(last["x"] - 3000, last["y"] - 3000) < 20 and abs(last["vl"]) < 1 and abs(last["vr"]) < 1
        print(f"\nkhepera4 table-1: {doc['result']['time_s']:.2f} s, final error {doc['result']['final_error_mm']:.2f} mm,"
              f" max |ye| {doc['result']['max_lateral_error_mm']:.2f} mm")
        # the emergency stop goes through the agent too
        r = client.post("/missions", json={"map": sc["map"], "goal": {"x": 200, "y": 300}, "speed_mm_s": 300})
        mid = r.json()["id"]
        wait_terminal(client, mid, 10, states=("running",))
        time.sleep(0.5)
        stop = client.post("/robot/stop").json()
        assert stop["mission"]["error"]["code"] == "emergency_stop"
        assert odom.wait_until(lambda d: abs(d["vl"]) < 1 and abs(d["vr"]) < 1, 1.0, since=time.monotonic())
