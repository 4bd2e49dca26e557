"""The service and the offline simulator run the same mission pipeline (issue 10): on every goal
of every paper scenario (nav/data/paper.json), a mission on the real service driving the real
sim_robot process (real Zenoh, real HTTP on loopback) and ``nav.tracking.simulate`` (the same
``nav.mission.MissionRun`` on a simulated clock) end the same way (state and error code) and
their final errors agree within 1 mm.

Both run with the service's settings: cruise 800 mm/s and a reference acceleration of
1000 mm/s^2 (so that the seven missions take ~70 s of robot time, split over two sim + service
stacks that run side by side), the default tolerance (20 mm), margin (10 mm), divergence bound
(150 mm) and goal timeout (20 s), the speed-normalised SMC. The simulator's wheel acceleration
limit is raised (``--max-accel 8000``) and its odometry published at 100 Hz, so that it is close
to the offline model (equation (1), wheels that follow the command at once); the service predicts
the pose across the odometry's age (latency compensation), the offline run has no latency.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import pytest

from nav.mission import GoalChecker, ProgressChecker, mission_controller, mission_reference
from nav.robot import KHEPERA_IV
from nav.scenarios import scenarios
from nav.tracking.reference import plan_backing_out
from nav.tracking.simulate import simulate
from tests.support.stack import PAPER, START, sim_and_service, wait_terminal

pytestmark = [pytest.mark.integration, pytest.mark.timeout(150), pytest.mark.serial]

SPEED_MM_S = 800.0
ACCEL_MM_S2 = 1000.0
TOLERANCE_MM = 20.0
MARGIN_MM = 10.0
DIVERGE_MM = 150.0
GOAL_TIMEOUT_S = 20.0
SERVICE_ARGS = ["--max-speed", f"{SPEED_MM_S:g}", "--accel", f"{ACCEL_MM_S2:g}"]
SIM_ARGS = ["--max-accel", "8000", "--rate", "100"]

#: (scenario, goal index) for each of the two stacks: about the same robot time on each
CASES = [(s["name"], i) for s in PAPER["scenarios"] for i in range(len(s["goals"]))]


def offline(name: str, goal: tuple[float, float]):
    """What ``simulate()`` says of the mission the service would drive."""
    s = scenarios()[name]
    move, res, _ = plan_backing_out(s.map, START[:2], goal, "auto", KHEPERA_IV, MARGIN_MM)
    assert res.ok, (name, goal, res.status, res.reason)
    ref = mission_reference(res.segments, START, SPEED_MM_S, ACCEL_MM_S2, TOLERANCE_MM, KHEPERA_IV, back_out=move)
    return simulate(res, s.map, START, controller=mission_controller("smc", SPEED_MM_S), reference=ref,
                    goal_checker=GoalChecker(TOLERANCE_MM),
                    progress_checker=ProgressChecker(DIVERGE_MM, GOAL_TIMEOUT_S))


def on_service(tmp_path, tag: str, cases: list[tuple[str, int]]) -> dict:
    """Run ``cases`` one after the other on one sim_robot + service stack; their documents."""
    out = {}
    with sim_and_service(tmp_path, SIM_ARGS, SERVICE_ARGS, db_name=f"{tag}.db") as stack:
        for name, i in cases:
            sdoc = next(s for s in PAPER["scenarios"] if s["name"] == name)
            goal = sdoc["goals"][i]
            stack.set_sim_pose(START)
            r = stack.client.post("/missions", json={"map": sdoc["map"], "goal": {"x": goal[0], "y": goal[1]},
                                                     "speed_mm_s": SPEED_MM_S, "planner": "auto"})
            assert r.status_code == 201, r.text
            out[(name, i)] = wait_terminal(stack.client, r.json()["id"], 60)
    return out


def split(cases, durations) -> tuple[list, list]:
    """Two lists of cases with about the same total duration (longest first, greedy)."""
    a, b, ta, tb = [], [], 0.0, 0.0
    for c in sorted(cases, key=lambda c: -durations[c]):
        if ta <= tb:
            a.append(c)
            ta += durations[c]
        else:
            b.append(c)
            tb += durations[c]
    return a, b


def test_service_and_offline_simulate_agree_on_every_paper_scenario(tmp_path):
    sims = {}
    for name, i in CASES:
        goal = tuple(map(float, next(s for s in PAPER["scenarios"] if s["name"] == name)["goals"][i]))
        sims[(name, i)] = offline(name, goal)
    assert len(sims) == 7  # tables 1-3 one goal each, tables 4 and 5 two
    first, second = split(CASES, {c: sims[c].time_s for c in CASES})
    with ThreadPoolExecutor(2) as pool:
        futures = [pool.submit(on_service, tmp_path, "a", first), pool.submit(on_service, tmp_path, "b", second)]
        docs = {k: v for f in futures for k, v in f.result().items()}
    rows = []
    for case in CASES:
        sim, doc = sims[case], docs[case]
        res = doc["result"]
        code = (doc.get("error") or {}).get("code")
        rows.append(f"{case[0]} goal {case[1]}: service {doc['state']}/{code} final error {res['final_error_mm']:.3f} "
                    f"mm, {res['time_s']:.2f} s; offline {sim.state}/{sim.code} {sim.final_error_mm:.3f} mm, "
                    f"{sim.time_s:.2f} s")
    print("\n" + "\n".join(rows))
    for case in CASES:
        sim, doc = sims[case], docs[case]
        res = doc["result"]
        assert (doc["state"], (doc.get("error") or {}).get("code")) == (sim.state, sim.code), (case, doc, rows)
        assert res["reached"] == sim.reached, (case, rows)
        assert abs(res["final_error_mm"] - sim.final_error_mm) <= 1.0, (case, rows)
        assert math.isfinite(res["final_error_mm"])
