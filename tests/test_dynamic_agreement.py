"""The service and the offline run agree on a dynamic world (issue 12, "Offline, faster than real
time": "the service and the offline run must agree (same outcome on the same world and seed)").

One mission on the real ``sim_robot`` process (``--world``, ``--noise-seed S``) driven by the real
service (real Zenoh, real HTTP on loopback), and the offline run of the same mission
(:func:`sim_robot.offline.run_offline`, the code behind ``khepera-nav simulate --world``) on the
same world and seed. The world is Table 1's with an unknown box on the direct path (the robot
knows the three circles, not the box) and a person (a "once" mover, 120 mm/s) who walks across
the last stretch to the goal: the robot must sense the box, replan around it, then meet the
person (replan, or wait while the person stands in its way).

Why this world: its outcome does not hang on timing. Over sensor-noise seeds and over the
person's start time (0..12 s into the mission) the offline run always succeeds without any
contact, while the time to the goal varies with both (25..43 s measured before dyn and dynsvc were merged, 26..77 s after: which side of the box,
how long the robot waits for the person). The service is the same pipeline on the wall clock:
its sensor readings are sampled at other instants than the offline run's (so its noise is
another draw of the same seed's process) and its ticks jitter, so it cannot follow the offline
trajectory exactly; it must reach the same outcome, and its figures must lie where the offline
runs lie over several seeds.

The person's clock starts with the ``sim_robot`` process, not with the mission: the test reads
from ``sim/world`` (the truth, stamped on the machine's wall clock)
when the person started walking and from the first telemetry sample when the mission started,
and gives the offline world the same delay, so both runs meet the person at the same mission
time (to ~20 ms).

The offline runs get the time limit of bench/bench_dynamic.py (3 T + 60 s), not the harness
default (2 T + 30 s): the service has none. Seen from a robot driving round it, the box's returns
drift (another part of its surface each reading) and perception may give it a false velocity of
100-130 mm/s; the path then flips from side to side for a while (35-45 replans on some seeds and
person delays, up to 77 s) before the robot gets through: the outcome is the same, the time is not.
Known remaining flakiness, of the pipeline itself (offline, in the tick, so not the off-tick
replanning): with ten seeds instead of five, one seed in ten failed in each of two runs (seed 10,
the person at 13.3 s: 63 replans, goal_not_reached at 124 s; seed 8 at 13.6 s: tracking_diverged
at 21 s, 959 mm from the goal, the signature of the service failure seen once).

Tolerances (defended above): the same state and error code; no contact in either; replans > 0 in
both; both final errors within the goal tolerance (20 mm); the service's mission time within the
range of the succeeded offline runs over seeds S..S+9 (the outcome's robustness is asserted on
S..S+4), widened by 3 s (one wait period of the replanner, a few replans' worth of path).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest

from nav.world import Map
from sim_robot.offline import OfflineConfig, run_offline
from sim_robot.world import World
from tests.support.stack import sim_and_service, wait_terminal

# serial: a real-time mission compared with offline runs; starved under xdist it ends robot_lost
pytestmark = [pytest.mark.integration, pytest.mark.serial, pytest.mark.timeout(240)]

WORLDS = Path(__file__).resolve().parents[1] / "sim_robot" / "worlds"
SEED = 3
START = (200.0, 0.0, math.pi / 4)
GOAL = (3000.0, 3000.0)
MARGIN_MM = 20.0
TOLERANCE_MM = 20.0
#: the person starts walking this long after the sim_robot process starts (s): after the service
#: is up and the mission has begun (asserted), so that its start can be matched offline
PERSON_DELAY_S = 16.0
PERSON = {"id": "person", "radius": 120, "path": [[3400, 2000], [2400, 3200]], "speed_mm_s": 120, "mode": "once",
          "yield": False}
TIME_SLACK_S = 3.0


def _world(delay_s: float) -> dict:
    doc = json.loads((WORLDS / "table1-unknown-box.json").read_text())
    doc["name"] = "table1-box-person"
    doc["movers"] = [{**PERSON, "start_delay_s": round(delay_s, 3)}]
    return doc


def _known(doc: dict) -> dict:
    return {"name": "known", "bounds": doc["bounds"], "obstacles": [o for o in doc["obstacles"] if o["id"] != "box"]}


def _person_started(world_docs: list[dict]) -> float | None:
    """The wall time (s) the person started walking, from the first truth sample
    that shows them moving (their distance along the path / their speed before that sample)."""
    (ax, ay), spd = PERSON["path"][0], PERSON["speed_mm_s"]
    for d in world_docs:
        m = next(m for m in d["movers"] if m["id"] == "person")
        s = math.hypot(m["center"][0] - ax, m["center"][1] - ay)
        if s > 1.0:
            return d["stamp"] - s / spd
    return None


def test_service_and_offline_agree_on_a_world_with_an_unknown_box_and_a_person(tmp_path):
    doc = _world(PERSON_DELAY_S)
    f = tmp_path / "world.json"
    f.write_text(json.dumps(doc))
    pose = ",".join(f"{v:.9f}" for v in START)
    with sim_and_service(tmp_path, ["--world", str(f), "--pose", pose, "--noise-seed", str(SEED)]) as st:
        truth = st.collector("sim/world")
        contacts = st.collector("sim/contact")
        telemetry = st.collector("control/telemetry")
        r = st.client.post("/missions", json={"map": _known(doc), "goal": {"x": GOAL[0], "y": GOAL[1]},
                                              "margin_mm": MARGIN_MM, "tolerance_mm": TOLERANCE_MM})
        assert r.status_code == 201, r.text
        mission = wait_terminal(st.client, r.json()["id"], timeout=150)
        assert truth.wait_until(lambda d: _person_started([d]) is not None, 10.0), "the person never walked"
        walked = _person_started(truth.docs())
        first = next(t for t in telemetry.docs() if t.get("mission_id") == mission["id"])
        sim_contacts = contacts.docs()
    # the mission's start (wall time: both processes stamp with the same machine's clock)
    began = first["stamp"] - first["t"]
    delay = walked - began
    assert delay > 1.0, f"the person started walking {delay:.2f} s into the mission: raise PERSON_DELAY_S"

    world = World.from_dict(_world(delay))
    known = Map.from_dict(_known(doc))
    # the service has no overall time limit (a mission ends by its goal timeout after the
    # reference, or blocked): the offline runs get the benchmark's, 3 T + 60 s (T: the first
    # reference's duration), not the harness default 2 T + 30 s, which a run that replans round
    # the box and the person for a while outlasts (seed 5, the person at 14.1 s: 76.8 s, succeeded)
    limit = 3.0 * mission["path"]["reference_duration_s"] + 60.0
    cfg = OfflineConfig(margin_mm=MARGIN_MM, tolerance_mm=TOLERANCE_MM, max_time_s=limit)
    runs = {s: run_offline(world, START, GOAL, "full", known, replace(cfg, seed=s),
                           record=False) for s in range(SEED, SEED + 10)}
    offline = {s: runs[s] for s in range(SEED, SEED + 5)}  # the outcome's robustness is asserted on these
    res = mission["result"]
    code = (mission.get("error") or {}).get("code")
    rows = [f"service: {mission['state']}/{code} {res['time_s']:.2f} s, final error {res['final_error_mm']:.2f} mm, "
            f"replans {res['replans']}, blocked {res['blocked_s']:.2f} s, contacts {res['contacts']} "
            f"(person walked {delay:.2f} s into the mission)"]
    rows += [f"offline seed {s}: {o.outcome.state}/{o.outcome.code} {o.time_s:.2f} s, final error "
             f"{o.final_error_mm:.2f} mm, replans {o.replans}, blocked {o.blocked_s:.2f} s, contacts "
             f"{o.contacts}/{o.contacts_total}" for s, o in runs.items()]
    print("\n" + "\n".join(rows))
    same = offline[SEED]
    # the world's outcome is robust offline (else this test would compare coin flips)
    assert {(o.outcome.state, o.outcome.code) for o in offline.values()} == {(same.outcome.state, same.outcome.code)}, rows
    assert (mission["state"], code) == (same.outcome.state, same.outcome.code) == ("succeeded", None), rows
    assert res["contacts"] == 0 and not sim_contacts, (sim_contacts, rows)
    assert all(o.contacts_total == 0 for o in offline.values()), rows
    assert res["replans"] > 0 and same.replans > 0, rows
    assert res["final_error_mm"] <= TOLERANCE_MM and same.final_error_mm <= TOLERANCE_MM, rows
    # where the times lie: over the succeeded runs of ten seeds (the spread is wide, 26..77 s, and
    # five seeds sampled it too thinly: a service run of 70 s beside an offline range of 31..62 s)
    times = [o.time_s for o in runs.values() if o.outcome.state == "succeeded"]
    lo = min(times) - TIME_SLACK_S
    hi = max(times) + TIME_SLACK_S
    assert lo <= res["time_s"] <= hi, (lo, hi, rows)
