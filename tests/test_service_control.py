"""End to end: cancel, emergency stop, pause/resume, 409 and preemption with the real processes.

Stop latency is measured as the issue asks: from the HTTP response to the first odometry sample
(received on ``{prefix}/odom`` by an independent subscriber) with both wheels below 1 mm/s. The
simulator's wheel acceleration limit is raised to 4000 mm/s^2 here (``--max-accel``): at the
Khepera's 1000 mm/s^2 the ramp from 400 mm/s alone takes 400 ms, whatever the software does;
the service zeroes the command before it answers either way (asserted on ``cmd/wheels``).
"""

from __future__ import annotations

import time

import pytest

from tests.support.stack import START, first_still_after, wait_terminal

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120), pytest.mark.serial]

OPEN_MAP = {"name": "open", "obstacles": [{"id": "far", "kind": "circle", "center": [-3000, -3000], "radius": 100}]}
GOAL = {"x": 4200, "y": 4000}  # ~5.6 m straight ahead of the start pose
SPEED = 400.0


STACK_OPTIONS = dict(sim_args=["--max-accel", "4000"])  # the module's ``stack`` (tests/conftest.py)


def start_mission(stack, cruise=True, goal=GOAL, **extra) -> str:
    stack.set_sim_pose(START)
    r = stack.client.post("/missions", json={"map": OPEN_MAP, "goal": goal, "speed_mm_s": SPEED, **extra})
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    wait_terminal(stack.client, mid, 10, states=("running",))
    if cruise:  # at cruise speed
        odom = stack.collector("odom")
        assert odom.wait_until(lambda d: abs(d["vl"]) > 0.95 * SPEED and abs(d["vr"]) > 0.95 * SPEED, 5.0,
                               since=time.monotonic())
    return mid


@pytest.mark.parametrize("how", ["cancel", "stop"])
def test_cancel_and_emergency_stop_halt_the_wheels_within_200_ms(stack, how):
    odom = stack.collector("odom")
    cmds = stack.collector("cmd/wheels")
    states = stack.collector("mission/state")
    mid = start_mission(stack)
    t_req, t_req_wall = time.monotonic(), time.time()
    r = stack.client.post(f"/missions/{mid}/cancel" if how == "cancel" else "/robot/stop")
    t_resp, t_resp_wall = time.monotonic(), time.time()
    assert r.status_code == 200, r.text
    doc = r.json() if how == "cancel" else r.json()["mission"]
    expected = ("canceled", None) if how == "cancel" else ("failed", "emergency_stop")
    assert doc["state"] == expected[0] and doc["id"] == mid
    if expected[1]:
        assert doc["error"]["code"] == expected[1]
    # the zero command was sent before the reply: judged by the command's own stamp (sender
    # clock), since its delivery to this subscriber may lag on a loaded machine
    zero = cmds.wait_until(lambda d: d["vl"] == 0.0 and d["vr"] == 0.0 and d["stamp"] >= t_req_wall - 0.001,
                           1.0, since=t_req)
    assert zero is not None and zero["stamp"] <= t_resp_wall + 0.005
    assert odom.wait_until(lambda d: abs(d["vl"]) < 1 and abs(d["vr"]) < 1, 1.0, since=t_resp)
    t_still = first_still_after(odom, t_resp)
    latency = t_still - t_resp
    print(f"\n{how}: wheels still {1e3 * latency:.0f} ms after the HTTP response "
          f"({1e3 * (t_still - t_req):.0f} ms after the request; HTTP round trip {1e3 * (t_resp - t_req):.0f} ms)")
    assert latency < 0.2
    # no further motion commands after the stop: judged by arrival order (one Zenoh session
    # delivers in publication order), from the zero command on: a command published before the
    # zero one (so before the reply) may reach this subscriber after the reply on a loaded machine
    # (it did once, in make test's serial pass at load 6 from other jobs); one published after it
    # cannot arrive before it
    time.sleep(0.3)
    after_zero = [d for t, _, d in cmds.samples if t >= t_req]
    after_zero = after_zero[next(i for i, d in enumerate(after_zero) if d is zero):]
    assert all(d["vl"] == 0.0 and d["vr"] == 0.0 for d in after_zero), [d for d in after_zero if d["vl"] or d["vr"]][:3]
    assert states.wait_until(lambda d: d.get("id") == mid and d["state"] == expected[0], 2.0, since=t_req)
    assert stack.client.get(f"/missions/{mid}").json()["state"] == expected[0]


def test_second_mission_gets_409_and_preempt_replaces_it(stack):
    mid = start_mission(stack, cruise=False)
    r = stack.client.post("/missions", json={"map": OPEN_MAP, "goal": GOAL})
    assert r.status_code == 409
    assert r.json()["detail"]["code"] == "mission_active" and mid in r.json()["detail"]["message"]
    assert stack.client.get(f"/missions/{mid}").json()["state"] == "running"
    r = stack.client.post("/missions", json={"map": OPEN_MAP, "goal": {"x": 600, "y": 600}, "speed_mm_s": SPEED,
                                             "preempt": True})
    assert r.status_code == 201
    old = stack.client.get(f"/missions/{mid}").json()
    assert old["state"] == "canceled" and old["error"]["code"] == "preempted"
    new = wait_terminal(stack.client, r.json()["id"], 30)
    assert new["state"] == "succeeded" and new["result"]["final_error_mm"] < 20


def test_pause_stops_the_robot_and_resume_completes(stack):
    odom = stack.collector("odom")
    mid = start_mission(stack, goal={"x": 2000, "y": 1800})
    t0 = time.monotonic()
    r = stack.client.post(f"/missions/{mid}/pause")
    assert r.status_code == 200 and r.json()["state"] == "paused"
    assert odom.wait_until(lambda d: abs(d["vl"]) < 1 and abs(d["vr"]) < 1, 1.0, since=t0)
    elapsed = stack.client.get(f"/missions/{mid}").json()["progress"]["elapsed_s"]
    time.sleep(1.0)
    doc = stack.client.get(f"/missions/{mid}").json()
    assert doc["state"] == "paused" and doc["progress"]["elapsed_s"] == pytest.approx(elapsed, abs=0.1)
    last = odom.latest()
    assert abs(last["vl"]) < 1 and abs(last["vr"]) < 1
    assert stack.client.post(f"/missions/{mid}/resume").json()["state"] == "running"
    final = wait_terminal(stack.client, mid, 60)
    assert final["state"] == "succeeded" and final["result"]["final_error_mm"] < 20
    assert final["result"]["max_lateral_error_mm"] < 30
