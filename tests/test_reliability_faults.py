"""Faults survived (issue 5), each with the real processes on loopback:

* the controller dies (SIGKILL of the service mid-mission): the robot stops by itself, through
  the simulator's deadman (Zenoh) and through the agent protocol's rules (``--hal khepera4``
  against sim_robot's protocol server: connection closed, or a controller that hangs);
* the robot vanishes (SIGKILL of sim_robot mid-mission): the mission fails ``robot_lost``, the
  service keeps answering, sees the robot come back and drives a new mission;
* the Zenoh link between service and robot stalls for 1 s (a pausable TCP proxy): the robot
  stops, the mission fails ``robot_lost`` and nothing drives on the late odometry;
* the robot is pushed 300 mm sideways mid-mission: ``tracking_diverged`` at the configured
  bound, wheels at zero.

(The service's restart and the database under a kill: ``test_reliability_restart.py``.)

Latencies are measured on an independent Zenoh subscriber connected to sim_robot itself: the
local receive time of the first ``{prefix}/odom`` sample with both wheels below 1 mm/s. Each
test prints its figures (``FIGURE ...``, see docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import time

import httpx
import pytest

from tests.support.netfault import PausableProxy
from tests.support.procs import (
    JsonCollector,
    free_port,
    query_json,
    start_sim_robot,
    wait_for,
    zenoh_session,
)
from tests.support.stack import (
    FAR_GOAL,
    OPEN_MAP,
    START,
    figure,
    first_still_after,
    last_sample_before,
    samples_after,
    sim_and_service,
    start_cruising,
    start_service,
    wait_connected,
    wait_terminal,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90), pytest.mark.serial]

SPEED = 400.0
STILL = 1.0  # mm/s: "wheels ~0"


def _still(d: dict) -> bool:
    return abs(d["vl"]) < STILL and abs(d["vr"]) < STILL


def _kill(proc, sig=signal.SIGKILL) -> float:
    t = time.monotonic()
    proc.send_signal(sig)
    return t


def _assert_stays_still(odom: JsonCollector, since: float, seconds: float, what: str) -> None:
    time.sleep(seconds)
    after = [d for _, d in samples_after(odom, since)]
    assert after, f"{what}: no odometry"
    assert all(_still(d) for d in after), f"{what}: the robot moved again: {[d for d in after if not _still(d)][:3]}"
    moved = math.hypot(after[-1]["x"] - after[0]["x"], after[-1]["y"] - after[0]["y"])
    assert moved < 0.5, f"{what}: moved {moved:.2f} mm"


# -- the controller dies -----------------------------------------------------------------------------
def test_service_killed_mid_mission_the_sim_deadman_stops_the_robot_within_300_ms(tmp_path):
    with sim_and_service(tmp_path, observe=("sim",)) as st:
        odom = st.collector("odom")
        start_cruising(st, SPEED)
        t_kill = _kill(st.service)
        st.service.wait(5)
        assert odom.wait_until(_still, 1.0, since=t_kill), odom.latest()
        latency = first_still_after(odom, t_kill, STILL) - t_kill
        figure("sim_deadman_stop_after_service_sigkill", 1e3 * latency,
               note=f"cruise {SPEED:.0f} mm/s, deadman 250 ms, odometry 50 Hz")
        assert latency < 0.3
        _assert_stays_still(odom, time.monotonic(), 0.5, "after the deadman stop")


@contextlib.contextmanager
def _khepera4_stack(tmp_path):
    """sim_robot serving the agent protocol (its own Zenoh keys under prefix ``simk``), an
    observer on its ground truth (a robot behind its agent publishes no Zenoh odometry), and a
    factory of services driving it with ``--hal khepera4``."""
    sim_zenoh, agent_port = free_port(), free_port()
    pose = ",".join(map(str, START))
    with contextlib.ExitStack() as es:
        es.enter_context(start_sim_robot(sim_zenoh, ["--pose", pose, "--protocol-port", str(agent_port),
                                                     "--prefix", "simk"]))
        session = es.enter_context(zenoh_session(sim_zenoh))
        odom = es.enter_context(JsonCollector(session, "simk/sim/truth"))
        assert odom.wait_count(3, 5.0)

        def service(name: str):
            return start_service(str(tmp_path / f"{name}.db"), [f"tcp/127.0.0.1:{sim_zenoh}"],
                                 ["--hal", "khepera4", "--robot-url", f"tcp://127.0.0.1:{agent_port}",
                                  "--initial-pose", pose])

        yield session, odom, service


def _khepera4_cruise(session, odom, client) -> str:
    query_json(session, "simk/sim/pose", json.dumps({"x": START[0], "y": START[1], "theta": START[2]}))
    client.post("/robot/pose", json={"x": START[0], "y": START[1], "theta": START[2]}).raise_for_status()
    r = client.post("/missions", json={"map": OPEN_MAP, "goal": FAR_GOAL, "speed_mm_s": SPEED})
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    assert odom.wait_until(lambda d: d["vl"] > 0.95 * SPEED and d["vr"] > 0.95 * SPEED, 8.0,
                           since=time.monotonic()), odom.latest()
    return mid


def test_khepera4_agent_stops_the_robot_when_the_controller_dies_or_hangs(tmp_path):
    """The agent protocol's deadman rule (docs/khepera4-protocol.md) through sim_robot's
    protocol server: rule 2 (connection closed: the service is SIGKILLed) and rule 1 (no
    command for 250 ms: the service is frozen with SIGSTOP, its TCP connection stays open)."""
    with _khepera4_stack(tmp_path) as (session, odom, service):
        # rule 2: the kernel closes the dead controller's connection
        with service("killed") as (proc, url, _), httpx.Client(base_url=url, timeout=10) as client:
            wait_connected(client)
            _khepera4_cruise(session, odom, client)
            t_kill = _kill(proc)
            proc.wait(5)
            assert odom.wait_until(_still, 1.0, since=t_kill), odom.latest()
            closed = first_still_after(odom, t_kill, STILL) - t_kill
        figure("agent_stop_after_service_sigkill", 1e3 * closed, note="khepera4 protocol, rule 2: connection closed")
        assert closed < 0.3
        # rule 1: a hung controller keeps its connection open but sends nothing
        with service("frozen") as (proc, url, _), httpx.Client(base_url=url, timeout=10) as client:
            wait_connected(client)
            _khepera4_cruise(session, odom, client)
            try:
                t_stop = _kill(proc, signal.SIGSTOP)
                assert odom.wait_until(_still, 1.0, since=t_stop), odom.latest()
                hung = first_still_after(odom, t_stop, STILL) - t_stop
                _assert_stays_still(odom, time.monotonic(), 0.4, "while the controller is frozen")
            finally:
                proc.kill()  # a stopped process would sit on SIGTERM until the teardown's timeout
                proc.wait(5)
        figure("agent_deadman_stop_after_service_sigstop", 1e3 * hung,
               note="khepera4 protocol, rule 1: no command for 250 ms")
        assert hung < 0.3


# -- the robot vanishes and comes back ------------------------------------------------------------------
def test_sim_robot_killed_mid_mission_fails_robot_lost_then_comes_back(tmp_path):
    with sim_and_service(tmp_path) as st:
        odom, states = st.collector("odom"), st.collector("mission/state")
        mid = start_cruising(st, SPEED)
        t_kill = _kill(st.sim)
        st.sim.wait(5)
        doc = wait_terminal(st.client, mid, 3.0)
        assert doc["state"] == "failed" and doc["error"]["code"] == "robot_lost", doc
        t_last_odom, _ = last_sample_before(odom, t_kill + 1.0)
        failed = states.wait_until(lambda d: d.get("id") == mid and d["state"] == "failed", 2.0)
        assert failed is not None
        t_failed = next(t for t, d in samples_after(states, t_kill) if d.get("id") == mid and d["state"] == "failed")
        detection = t_failed - t_last_odom
        figure("robot_lost_after_last_odometry", 1e3 * detection, note="sim_robot SIGKILLed, stale limit 300 ms")
        assert 0.0 < detection < 0.5
        # the service keeps answering and says the robot is gone
        assert st.client.get("/health").status_code == 200
        robot = st.client.get("/robot").json()
        assert robot["connected"] is False
        assert wait_for(lambda: st.client.get("/robot").json()["backend"]["alive"] is False, 3.0, 0.05)
        r = st.client.post("/missions", json={"map": OPEN_MAP, "goal": [900, 700]})
        assert r.status_code == 503 and r.json()["detail"]["code"] == "robot_offline"
        # the robot comes back on the same port: the service sees it and takes new missions
        with start_sim_robot(st.sim_port, ["--pose", ",".join(map(str, START))]):
            t_up = time.monotonic()
            wait_connected(st.client, 10.0)
            back = time.monotonic() - t_up
            figure("robot_back_seen_after_restart", 1e3 * back, note="from sim_robot's ready line to GET /health connected")
            assert st.client.get("/robot").json()["backend"]["alive"] is True
            r = st.client.post("/missions", json={"map": OPEN_MAP, "goal": [900, 700], "speed_mm_s": SPEED})
            assert r.status_code == 201, r.text
            done = wait_terminal(st.client, r.json()["id"], 30)
            assert done["state"] == "succeeded", done
            assert st.client.get(f"/missions/{mid}").json()["error"]["code"] == "robot_lost"


# -- the link stalls -------------------------------------------------------------------------------------
def test_zenoh_link_stalled_for_1_s_fails_safe(tmp_path):
    sim_port = free_port()
    with PausableProxy(sim_port) as proxy, \
            sim_and_service(tmp_path, sim_port=sim_port, connect=[f"tcp/127.0.0.1:{proxy.port}"],
                            observe=("sim",)) as st:
        assert proxy.connections >= 1
        odom = st.collector("odom")
        mid = start_cruising(st, SPEED)
        t_pause = proxy.pause()
        failed_at = wait_for(lambda: st.client.get(f"/missions/{mid}").json()["state"] == "failed"
                             and time.monotonic(), 2.0, 0.005)
        assert failed_at, st.client.get(f"/missions/{mid}").json()
        doc = st.client.get(f"/missions/{mid}").json()
        assert doc["error"]["code"] == "robot_lost", doc
        detection = failed_at - t_pause
        assert odom.wait_until(_still, 1.0, since=t_pause), odom.latest()
        stopped = first_still_after(odom, t_pause, STILL) - t_pause
        assert not st.client.get("/robot").json()["connected"]
        time.sleep(max(0.0, 1.0 - (time.monotonic() - t_pause)))
        t_resume = proxy.resume()
        # the late odometry and commands arrive now; nothing may move
        assert wait_for(lambda: st.client.get("/robot").json()["connected"], 5.0, 0.02)
        reconnected = time.monotonic() - t_resume
        _assert_stays_still(odom, t_resume, 1.0, "after the link came back")
        last = st.client.get("/robot").json()["last_command"]
        assert last["vl"] == 0.0 and last["vr"] == 0.0
        assert st.client.get(f"/missions/{mid}").json()["state"] == "failed"
        figure("link_stall_mission_failed_after", 1e3 * detection, note="proxy paused; stale limit 300 ms")
        figure("link_stall_wheels_still_after", 1e3 * stopped, note="sim deadman, 250 ms")
        figure("link_back_odometry_fresh_after", 1e3 * reconnected)
        assert detection < 0.5 and stopped < 0.3
        # fail-safe, not fail-dead: a new mission drives once the link is back
        r = st.client.post("/missions", json={"map": OPEN_MAP, "goal": [900, 700], "speed_mm_s": SPEED})
        assert r.status_code == 201, r.text
        assert wait_terminal(st.client, r.json()["id"], 30)["state"] == "succeeded"


# -- tracking diverges -------------------------------------------------------------------------------------
def test_robot_pushed_sideways_fails_tracking_diverged_at_the_configured_bound(tmp_path):
    with sim_and_service(tmp_path, service_args=["--diverge-mm", "120"], observe=("sim",)) as st:
        odom = st.collector("odom")
        speed = 300.0
        mid = start_cruising(st, speed)
        x, y, th = (query_json(st.session, "khepera/sim/pose")[k] for k in ("x", "y", "theta"))
        push = (x - 300.0 * math.sin(th), y + 300.0 * math.cos(th), th)  # 300 mm to the left
        t_push = time.monotonic()
        query_json(st.session, "khepera/sim/pose", json.dumps(dict(zip(("x", "y", "theta"), push))))
        doc = wait_terminal(st.client, mid, 3.0)
        t_failed = time.monotonic()
        assert doc["state"] == "failed" and doc["error"]["code"] == "tracking_diverged", doc
        assert "120 mm" in doc["error"]["message"], doc["error"]
        assert doc["result"]["max_lateral_error_mm"] > 120
        assert odom.wait_until(_still, 2.0, since=t_push), odom.latest()
        t_still = first_still_after(odom, t_push, STILL)
        final = odom.latest()
        drift = math.hypot(final["x"] - push[0], final["y"] - push[1])
        figure("diverged_detected_after_push", 1e3 * (t_failed - t_push),
               note="upper bound: includes the REST polling; 300 mm push, bound 120 mm")
        figure("diverged_wheels_still_after_push", 1e3 * (t_still - t_push), note="decelerating at 1000 mm/s^2")
        figure("diverged_travel_after_push", drift, "mm", note=f"from {speed:.0f} mm/s")
        # it stopped where it was pushed to instead of driving anywhere: braking at the wheels'
        # 1000 mm/s^2 (v^2 / 2a), plus up to 60 ms at speed (odometry period, tick, transport)
        assert drift < speed ** 2 / 2000.0 + 0.06 * speed + 20.0
        last = st.client.get("/robot").json()["last_command"]
        assert last["vl"] == 0.0 and last["vr"] == 0.0
        _assert_stays_still(odom, time.monotonic(), 0.3, "after the divergence")
