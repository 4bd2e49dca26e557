"""Perception, replanning, safety and waiting: unit tests with synthetic readings on a
ManualClock, and the whole pipeline on the real simulator's physics and sensors (offline)."""

from __future__ import annotations

import math

import pytest

from nav.clock import ManualClock
from nav.mission import (GoalChecker, MissionRun, Replanner, RobotSample, SafetyMonitor, mission_controller,
                         mission_result)
from nav.perception import Perception, SensedObstacle, ir_distance_mm
from nav.segments import Line
from nav.tracking.reference import Reference
from nav.world import Bounds, CircleObstacle, Map
from tests.dynamic_offline import run_world

R = 70.4


def _feed_us(p: Perception, t: float, front=None, left45=None, right45=None, pose=(0.0, 0.0, 0.0)):
    p.add_pose(t, pose)
    p.add_ultrasonic(t, [None, left45, front, right45, None])
    p.update(t)


# -- perception ------------------------------------------------------------------------------------
def test_ir_inverse_model_matches_the_simulator():
    for d in (0.0, 30.0, 60.0, 119.0):
        v = round(1023 * (1 - d / 120.0) ** 2)
        assert abs(ir_distance_mm(v) - d) < 3.0


def test_returns_cluster_into_one_circle_per_thing():
    p = Perception()
    for k in range(5):
        _feed_us(p, 0.1 * k, front=500.0, right45=700.0)
    obs = p.obstacles()
    assert len(obs) == 2
    front = min(obs, key=lambda o: abs(o.center[1]))
    assert abs(front.center[0] - (R + 500.0)) < 40 and abs(front.center[1]) < 40
    assert front.velocity is None and front.hits == 5
    side = max(obs, key=lambda o: abs(o.center[1]))
    assert side.center[1] < -300  # right 45 degrees


def test_returns_on_the_known_map_are_ignored():
    known = Map.build([CircleObstacle("wall", (R + 500.0 + 100.0, 0.0), 100.0)])
    p = Perception(known)
    for k in range(5):
        _feed_us(p, 0.1 * k, front=500.0)
    assert p.obstacles() == [] and p.points_ignored_map == 5
    # a return beyond the bounds is the bounds (a known wall)
    p2 = Perception(Map.build([], Bounds(-1000, -1000, 500, 1000)))
    _feed_us(p2, 0.0, front=600.0)
    assert p2.obstacles() == []


def test_free_space_through_an_obstacle_forgets_it_and_so_does_time():
    p = Perception(forget_misses=3, static_timeout_s=5.0)
    _feed_us(p, 0.0, front=600.0)
    assert len(p) == 1
    for k in range(1, 3):
        _feed_us(p, 0.1 * k, front=None)  # the beam passes through where it was
    assert len(p) == 1  # two misses: kept (one could be a dropout)
    _feed_us(p, 0.3, front=None)
    assert len(p) == 0
    # a beam that stops short of it does not clear it; time does
    _feed_us(p, 1.0, front=600.0)
    _feed_us(p, 1.1, front=300.0)
    assert any(abs(o.center[0] - (R + 600.0)) < 50 for o in p.obstacles())
    p.update(6.5)
    assert not any(abs(o.center[0] - (R + 600.0)) < 50 for o in p.obstacles())


def test_a_moving_thing_gets_a_velocity_estimate_and_is_predicted():
    p = Perception()
    # something 1500 mm ahead coming at the robot at 300 mm/s, seen at 10 Hz for 2 s
    for k in range(21):
        t = 0.1 * k
        _feed_us(p, t, front=1400.0 - 300.0 * t)
    (ob,) = p.obstacles()
    assert ob.velocity is not None
    assert abs(ob.velocity[0] + 300.0) < 60.0 and abs(ob.velocity[1]) < 40.0
    later = p.obstacles(now=2.5)[0]
    assert later.center[0] < ob.center[0] - 100.0  # moved by its velocity
    # a static thing seen the same way has none
    q = Perception()
    for k in range(21):
        _feed_us(q, 0.1 * k, front=800.0)
    assert q.obstacles()[0].velocity is None


def test_readings_are_placed_with_the_pose_at_their_stamp():
    p = Perception()
    p.add_pose(0.0, (0.0, 0.0, 0.0))
    p.add_pose(1.0, (1000.0, 0.0, 0.0))
    p.add_ultrasonic(0.5, [None, None, 400.0, None, None])  # the robot was at x = 500 then
    (ob,) = p.obstacles()
    assert abs(ob.center[0] - (500.0 + R + 400.0)) < 40.0


# -- replanning trigger ----------------------------------------------------------------------------------
def _line_ref(length=3000.0, speed=200.0, v0=0.0):
    return Reference([Line((0.0, 0.0), (length, 0.0))], cruise_speed_mm_s=speed, start_point=(0.0, 0.0),
                     heading=0.0, start_speed_mm_s=v0)


def _ob(center, radius=100.0, velocity=None, t=0.0):
    return SensedObstacle("s1", center, radius, velocity, t, t, 5)


def test_replan_trigger_static_and_predicted_mover():
    rp = Replanner(Map.build([], Bounds(-1000, -1500, 4000, 1500)), (3000.0, 0.0), margin_mm=20.0, horizon_s=3.0, budget_s=1.0)
    ref = _line_ref()
    pose = (0.0, 0.0, 0.0)
    assert rp.conflicts(ref, 0.0, pose, [_ob((1500.0, 150.0))])  # 150 - 100 - 70 < 20
    assert not rp.conflicts(ref, 0.0, pose, [_ob((1500.0, 400.0))])
    assert not rp.conflicts(ref, 1800.0, pose, [_ob((1500.0, 150.0))])  # already behind
    # a mover 800 mm beside the path walking toward it at 300 mm/s crosses it within 3 s, where
    # the robot gets about then (x = 500 mm, 2.5 s at 200 mm/s)
    assert rp.conflicts(ref, 0.0, pose, [_ob((500.0, 800.0), velocity=(0.0, -300.0))])
    assert not rp.conflicts(ref, 0.0, pose, [_ob((500.0, 800.0), velocity=(0.0, 300.0))])
    # the new path goes around the predicted sweep too
    r = rp.replan(pose, [_ob((1500.0, 800.0), velocity=(0.0, -300.0))], start_speed_mm_s=150.0)
    assert r.ok and r.reference is not None and len(r.circles) > 1
    assert not rp.conflicts(r.reference, 0.0, pose, [_ob((1500.0, 800.0), velocity=(0.0, -300.0))])
    assert r.plan_time_ms < 1000.0


def test_the_path_is_kept_while_the_stretch_ahead_stays_valid():
    """Hysteresis: only the rest of the path within the look-ahead is checked; a mover is checked
    against when the robot gets there (the old rule replanned for both: back and forth)."""
    rp = Replanner(Map.build([], Bounds(-1000, -1500, 4000, 1500)), (3000.0, 0.0), margin_mm=20.0,
                   horizon_s=3.0, lookahead_mm=1500.0)
    ref = _line_ref()
    pose = (0.0, 0.0, 0.0)
    far = _ob((2500.0, 0.0))  # on the path, 2.5 m ahead: checked again when nearer
    assert not rp.conflicts(ref, 0.0, pose, [far])
    assert rp.conflicts(ref, 1200.0, (1200.0, 0.0, 0.0), [far])
    # a mover crossing 1500 mm ahead now, gone long before the robot gets there (7.5 s)
    crossing = _ob((1500.0, 300.0), velocity=(0.0, -300.0))
    assert not rp.conflicts(ref, 0.0, pose, [crossing])
    # a mover walking down the path toward the robot meets it
    assert rp.conflicts(ref, 0.0, pose, [_ob((1400.0, 0.0), velocity=(-150.0, 0.0))])


def test_a_cluster_grown_over_the_robot_conflicts_only_with_a_path_going_deeper():
    rp = Replanner(Map.build([], Bounds(-1000, -1500, 4000, 1500)), (3000.0, 0.0), margin_mm=20.0)
    ref = _line_ref()
    # the robot at x = 0 already 40 mm inside a cluster's margin behind and beside it; the path leads away
    inside = _ob((-150.0, 120.0), radius=150.0)
    assert not rp.conflicts(ref, 0.0, (0.0, 0.0, 0.0), [inside])
    # the same cluster ahead: the path goes into it
    assert rp.conflicts(ref, 0.0, (0.0, 0.0, 0.0), [_ob((150.0, 120.0), radius=150.0)])


def test_new_reference_starts_at_the_current_speed():
    ref = _line_ref(v0=150.0)
    assert abs(ref.sample(0.0).v - 150.0) < 1e-6
    assert abs(ref.sample(0.02).v - 150.0) <= 300.0 * 0.02 + 1e-6  # within the acceleration limit of 300 mm/s^2
    assert _line_ref().sample(0.0).v == 0.0


# -- safety -------------------------------------------------------------------------------------------
def _ir(front=0, back=0, front_left=0):
    return [0, 0, front_left, front, 0, 0, 0, back]


def test_safety_stop_and_slow_zones_in_the_direction_of_motion():
    sm = SafetyMonitor()
    sm.add_proximity(0.0, _ir(front=600))  # ~27 mm ahead
    assert sm.check(0.0, 200.0, 0.0).zone == "stop"
    assert sm.check(0.0, -200.0, 0.0).zone == "free"  # reversing away from it
    assert sm.check(0.0, 0.0, 1.0).zone == "free"  # turning on the spot: a disk moves no rim outward
    sm.add_proximity(0.1, _ir(back=600))
    assert sm.check(0.1, -100.0, 0.0).zone == "stop"
    assert sm.check(0.1, 100.0, 0.0).zone == "free"
    sm2 = SafetyMonitor(max_speed_mm_s=400.0)
    sm2.add_ultrasonic(0.0, [None, None, 300.0, None, None])
    v = sm2.check(0.0, 300.0, 0.0)
    assert v.zone == "slow" and 0 < v.limit_mm_s < 300.0
    sm2.add_ultrasonic(0.1, [None, None, None, None, None])  # too close for the ultrasonic now
    assert sm2.check(0.2, 100.0, 0.0).zone != "free"  # remembered, brought closer by the driving
    # a stale reading is not used
    assert sm2.check(5.0, 100.0, 0.0).zone == "free"
    off = SafetyMonitor(enabled=False)
    off.add_proximity(0.0, _ir(front=1000))
    assert off.check(0.0, 200.0, 0.0).zone == "free"


# -- the run: waiting, blocked, safety with perception off ------------------------------------------------
def test_no_path_waits_then_fails_blocked_naming_the_obstacle():
    clock = ManualClock()
    known = Map.build([], Bounds(-500, -250, 3500, 250))
    ref = _line_ref(2000.0)
    per = Perception(known, static_timeout_s=100.0)
    rp = Replanner(known, (2000.0, 0.0), margin_mm=10.0, budget_s=1.0)
    run = MissionRun("m", ref, mission_controller("smc", 200.0), (2000.0, 0.0), goal_checker=GoalChecker(),
                     world=known, clock=clock, perception=per, replanner=rp, block_timeout_s=2.0)
    pose = (0.0, 0.0, 0.0)
    stopped_at = None
    for k in range(200):
        now = clock.monotonic()
        if k % 5 == 0:  # a wall across the corridor, 600 mm ahead, seen by three sensors
            run.feed_ultrasonic(now, [None, 650.0 * math.sqrt(2) - 100, 600.0, 650.0 * math.sqrt(2) - 100, None])
        vl, vr = run.tick(RobotSample(pose, (0.0, 0.0), now), now)
        if run.waiting and stopped_at is None:
            stopped_at = now
            assert vl == 0.0 and vr == 0.0
            assert run.progress(now)["waiting"] is True
        if run.outcome is not None:
            break
        clock.advance(0.02)
    assert stopped_at is not None
    assert run.outcome is not None and run.outcome.code == "blocked"
    assert "s1" in run.outcome.message
    assert run.blocked_s >= 2.0
    res = mission_result(run)
    assert res.dynamic()["blocked_s"] >= 2.0 and res.outcome.state == "failed"


def test_safety_stops_the_robot_with_perception_off_and_it_never_touches():
    from nav.scenarios import start_pose

    run, res, contacts, gap, _ = run_world("table1-unknown-box.json", start_pose(), (3000.0, 3000.0),
                                           {"1", "2", "3"}, perception=False, block_timeout_s=3.0, max_s=60.0)
    assert run.perception is None and run.replans == 0
    assert res.outcome.code == "blocked", res.outcome
    assert "safety" in res.outcome.message
    assert not contacts and gap > 0.0


# -- the whole pipeline on the simulator's physics and sensors (offline) ------------------------------------
def test_unknown_box_on_the_table_1_path_is_sensed_avoided_and_the_goal_reached():
    from nav.scenarios import start_pose

    run, res, contacts, gap, _ = run_world("table1-unknown-box.json", start_pose(), (3000.0, 3000.0),
                                           {"1", "2", "3"})
    assert res.outcome.state == "succeeded", res.outcome
    assert run.replans >= 1 and not contacts and gap > 0.0
    assert res.dynamic()["contacts"] == 0
    # blind (today's behaviour), the same mission drives into the box
    blind, bres, bcontacts, _, _ = run_world("table1-unknown-box.json", start_pose(), (3000.0, 3000.0),
                                             {"1", "2", "3"}, perception=False, safety=False, max_s=60.0)
    assert bcontacts and bres.outcome.state != "succeeded"


def test_a_person_walking_down_the_corridor_is_never_touched():
    run, res, contacts, gap, _ = run_world("corridor-person.json", (300.0, 600.0, 0.0), (5700.0, 600.0),
                                           {"wall-south", "wall-north"})
    at_fault = [c for c in contacts if c["robot_speed_toward_mm_s"] > 1.0]
    assert not at_fault, contacts
    assert res.outcome.state == "succeeded", res.outcome


def test_the_mission_request_takes_block_timeout_s_and_refuses_bad_values():
    from pydantic import ValidationError

    from service.schemas import MissionRequest

    req = MissionRequest.model_validate({"map": {"obstacles": []}, "goal": {"x": 1, "y": 2}, "block_timeout_s": 5})
    assert req.block_timeout_s == 5.0
    assert MissionRequest.model_validate({"map": {"obstacles": []}, "goal": {"x": 1, "y": 2}}).block_timeout_s == 30.0
    for bad in (0, -1, 1e9, "soon"):
        with pytest.raises(ValidationError, match="block_timeout_s"):
            MissionRequest.model_validate({"map": {"obstacles": []}, "goal": {"x": 1, "y": 2}, "block_timeout_s": bad})


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._d = data

    def to_bytes(self) -> bytes:
        return self._d


class _Sample:
    def __init__(self, data: bytes) -> None:
        self.payload = _Payload(data)


def test_the_sim_backend_keeps_the_newest_sensor_readings_and_drops_bad_ones():
    from hal.abilities import ProximitySensor, UltrasonicSensor
    from hal.sim import SimBackend

    hal = SimBackend(config=None)
    assert isinstance(hal, UltrasonicSensor) and isinstance(hal, ProximitySensor)
    assert hal.ultrasonic_reading() is None and hal.proximity() is None
    hal._on_ultrasonic(_Sample(b'{"stamp": 1.0, "seq": 1, "ranges_mm": [null, 300.5, 1000, null, 2500]}'))
    hal._on_proximity(_Sample(b'{"stamp": 1.0, "seq": 1, "values": [0, 0, 10, 900, 0, 0, 0, 0]}'))
    ranges, stamp = hal.ultrasonic_reading()
    assert ranges == (None, 300.5, 1000.0, None, 2500.0) and stamp == 1.0
    assert hal.proximity_reading() == ((0, 0, 10, 900, 0, 0, 0, 0), 1.0)
    assert hal.proximity() == (0, 0, 10, 900, 0, 0, 0, 0)
    for bad in (b"not json", b'{"ranges_mm": [1, 2]}', b'{"ranges_mm": [NaN, 1, 1, 1, 1]}',
                b'{"ranges_mm": ["a", 1, 1, 1, 1]}', b'{"values": [2000, 0, 0, 0, 0, 0, 0, 0]}', b"\xff" * 5000):
        hal._on_ultrasonic(_Sample(bad))
        hal._on_proximity(_Sample(bad))
    assert hal.ultrasonic_reading()[0] == ranges and hal.proximity() == (0, 0, 10, 900, 0, 0, 0, 0)
    assert hal.sensor_drops == 12


# -- the safety layer on the wheel command; the stop; the replanning latency --------------------------------
def test_safety_checks_the_controllers_translation_while_the_reference_turns_on_the_spot():
    """At the corner the reference turns on the spot (v = 0), but the robot is 60 mm behind it, so
    the tracking controller drives forward while turning: with something 9 mm ahead the command
    must not translate toward it (the old check looked at the reference's v = 0: free)."""
    clock = ManualClock()
    ref = Reference([Line((0.0, 0.0), (300.0, 0.0)), Line((300.0, 0.0), (300.0, 2000.0))],
                    cruise_speed_mm_s=200.0, start_point=(0.0, 0.0), heading=0.0)
    run = MissionRun("m", ref, mission_controller("smc", 200.0), (300.0, 2000.0), clock=clock,
                     safety=SafetyMonitor())
    forward = []
    for k in range(400):
        now = clock.monotonic()
        rs = ref.sample(now)
        turning = rs.v == 0.0 and rs.w != 0.0 and rs.x > 299.0
        pose = (rs.x - 60.0, 0.0, rs.theta) if turning else (rs.x, rs.y, rs.theta)
        if turning:
            run.feed_proximity(now, _ir(front=850))  # ~9 mm ahead of the front sensor
        vl, vr = run.tick(RobotSample(pose, (0.0, 0.0), now), now)
        if turning:
            forward.append(0.5 * (vl + vr))
        clock.advance(0.02)
        if len(forward) >= 10:
            break
    assert len(forward) >= 10
    assert max(forward) <= 1e-9, forward


def test_a_stop_ends_the_translation_first_and_brakes_the_turn_symmetrically():
    """A robot turning left while going forward at 30 mm/s is stopped: the command is the turn on
    the spot of its current wheel speeds, so both wheels brake alike (by 30 mm/s each) and the
    translation ends at the full acceleration limit; setting both wheels to zero would brake the
    outer one 260 mm/s and the inner one 200 mm/s: it would go on translating."""
    clock = ManualClock()
    ref = _line_ref(2000.0)
    run = MissionRun("m", ref, mission_controller("smc", 200.0), (2000.0, 0.0), clock=clock, safety=SafetyMonitor())
    run.tick(RobotSample((0.0, 0.0, 0.0), (0.0, 0.0), 0.0), 0.0)
    clock.set(0.02)
    run.feed_proximity(0.02, _ir(front=900))  # ~6 mm ahead
    moving = RobotSample((0.0, 0.0, 0.0), (30.0, 460.0 / run.robot.wheel_distance_mm), 0.02, wheels=(-200.0, 260.0))
    vl, vr = run.tick(moving, 0.02)
    assert abs(vl + vr) < 1e-9 and abs(vr - 230.0) < 1e-9
    assert abs((vl - -200.0) - (vr - 260.0)) < 1e-9  # both wheels change alike
    # once still, the turn changes by at most the acceleration limit per tick from the wheels' own
    # (not the last command's: wheels far from it would both accelerate alike, a creep going on)
    clock.set(0.04)
    vl2, vr2 = run.tick(RobotSample((0.0, 0.0, 0.0), (0.0, 0.0), 0.04, wheels=(-20.0, 20.0)), 0.04)
    assert abs(vl2 + vr2) < 1e-9 and abs(vr2 - 20.0) <= run.robot.max_accel_mm_s2 * 0.02 + 1e-9


def test_something_closing_in_from_the_side_stops_the_translation():
    """A mover arrives from the right while the robot drives forward: outside the swept corridor,
    but the IR ring sees the return closing in; the robot is stopped before it arrives (a mover
    walking into a still robot is not the robot's fault)."""
    sm = SafetyMonitor()
    right = lambda v: [0, 0, 0, 0, 0, v, 0, 0]  # noqa: E731 - the right (-90 degrees) sensor
    sm.add_proximity(0.0, right(200))  # ~66 mm
    sm.add_proximity(0.1, right(400))  # ~45 mm: closing at ~210 mm/s
    v = sm.check(0.1, 100.0, 0.0)  # beside the robot: outside the corridor, but it comes at the robot
    assert v.zone == "stop" and "closing" in v.reason
    sm.add_proximity(0.2, right(600))  # ~27 mm
    assert sm.approaching(0.2)
    behind = SafetyMonitor()
    behind.add_proximity(0.0, [0, 0, 0, 0, 0, 0, 0, 200])
    behind.add_proximity(0.1, [0, 0, 0, 0, 0, 0, 0, 400])
    assert behind.check(0.1, 100.0, 0.0).zone == "free"  # from behind: the robot drives away from it
    # the mover arrives on the right-front: the robot drives toward its side
    sm2 = SafetyMonitor()
    front_right = lambda v: [0, 0, 0, 0, v, 0, 0, 0]  # noqa: E731
    sm2.add_proximity(0.0, front_right(150))
    sm2.add_proximity(0.1, front_right(450))  # ~40 mm, closing at ~300 mm/s
    v = sm2.check(0.1, 30.0, 0.0)
    assert v.zone == "stop" and "closing" in v.reason
    assert sm2.check(0.1, -30.0, 0.0).zone == "free"  # backing away from it


def test_replan_latency_runs_from_the_triggering_readings_stamp_and_decisions_need_fresh_data():
    clock = ManualClock()
    known = Map.build([], Bounds(-500, -1500, 3500, 1500))
    ref = _line_ref(3000.0)
    per = Perception(known)
    rp = Replanner(known, (3000.0, 0.0), margin_mm=10.0, budget_s=1.0)
    run = MissionRun("m", ref, mission_controller("smc", 200.0), (3000.0, 0.0), world=known, clock=clock,
                     perception=per, replanner=rp)
    pose = (0.0, 0.0, 0.0)
    run.tick(RobotSample(pose, (0.0, 0.0), 0.0), 0.0)
    # a box 600 mm ahead, in a reading taken 60 ms before the tick that gets it
    clock.set(0.1)
    run.feed_ultrasonic(0.04, [None, None, 600.0, None, None])
    run.tick(RobotSample(pose, (0.0, 0.0), 0.1), 0.1)
    assert run.replans == 1 and len(run.replan_latencies_ms) == 1
    lat = run.replan_latencies_ms[0]
    assert 60.0 <= lat < 60.0 + 1000.0  # the age at the tick plus the tick's compute (no timing target here)
    # no new reading: no replanning decision, whatever the sensed obstacles do
    n = per.updates
    for k in range(2, 10):
        clock.set(0.1 + 0.02 * k)
        run.tick(RobotSample(pose, (0.0, 0.0), clock.monotonic()), clock.monotonic())
    assert run.replans == 1 and per.updates == n


def test_a_cluster_over_the_robot_is_planned_around_on_its_far_side():
    """A sensed circle whose estimate covers the robot's disk: the planner gets the part beyond
    the robot's rim (the old circle shrunk about its centre vanished, and the new path led
    straight into what stopped the robot)."""
    # a generous budget: this is about the geometry (the 12 ms default is a wall-clock limit)
    rp = Replanner(Map.build([], Bounds(-1000, -1500, 4000, 1500)), (3000.0, 0.0), margin_mm=10.0, budget_s=1.0)
    ob = _ob((60.0, 0.0), radius=120.0)  # centre 60 mm ahead of the robot's centre
    (c,) = rp.circles([ob], (0.0, 0.0))
    assert c.radius >= 50.0 and c.center[0] > R  # ahead, clear of the robot's disk
    assert abs(c.center[0] - c.radius - (R + 1.0)) < 1e-6  # from the rim on
    assert abs(c.center[0] + c.radius - (60.0 + 120.0 + rp.inflate_mm)) < 1e-6  # to the far edge
    r = rp.replan((0.0, 0.0, 0.0), [ob])
    assert r.ok and r.reference is not None
    assert abs(r.reference.sample(r.reference.duration_s * 0.3).y) > 50.0  # around it, not through


# -- the static hypothesis (static things get no velocity, movers do) ----------------------------
def _sim_world(obstacles, movers=()):
    from sim_robot.world import World

    return World.from_dict({"name": "t", "bounds": {"xmin": -1000, "ymin": -1500, "xmax": 5000, "ymax": 1500},
                            "obstacles": list(obstacles), "movers": list(movers)})


def _drive_past(p: Perception, sim, t0: float, t1: float, path):
    """Feed ``p`` the simulator's IR and ultrasonic readings at 10 Hz, the robot placed along
    ``path(t)`` -> pose (teleported: the readings are the simulator's own sensor model)."""
    k = 0
    while t0 + 0.1 * k <= t1 + 1e-9:
        t = t0 + 0.1 * k
        sim.advance_to(t)
        pose = path(t)
        sim.set_pose(*pose)
        p.add_pose(t, pose)
        p.add_proximity(t, sim.proximity())
        p.add_ultrasonic(t, sim.ultrasonic())
        p.update(t)
        k += 1


def test_a_static_box_passed_by_a_moving_robot_gets_no_velocity():
    """Each reading of a robot driving past a box sees another part of its surface (the echo is
    the nearest point in a 30-degree cone, placed on the axis): the points' centre drifts. The
    filter alone (the default) makes a mover of it (100-300 mm/s); with ``static_hypothesis`` the
    returns stay consistent with a static thing (nothing where an earlier beam saw free space), so
    no velocity."""
    from sim_robot.sim import Simulator

    box = {"id": "box", "kind": "polygon", "points": [[1500, 150], [1800, 150], [1800, 400], [1500, 400]]}
    for y0, seed in ((0.0, 1), (-100.0, 2), (60.0, 3)):
        sim = Simulator(pose=(0.0, y0, 0.0), world=_sim_world([box]), noise_seed=seed, deadman_s=None)
        p = Perception(static_hypothesis=True)
        worst = 0.0
        for k in range(40):  # 200 mm/s along x for 4 s, then a turn on the spot
            _drive_past(p, sim, 0.1 * k, 0.1 * k, lambda t: (200.0 * t, y0, 0.0))
            for ob in p.obstacles():
                if ob.velocity is not None:
                    worst = max(worst, math.hypot(*ob.velocity))
        _drive_past(p, sim, 4.0, 6.0, lambda t: (800.0, y0, 0.8 * (t - 4.0)))
        for ob in p.obstacles():
            if ob.velocity is not None:
                worst = max(worst, math.hypot(*ob.velocity))
        assert len(p) >= 1 and worst == 0.0, (y0, worst, p.obstacles())


def test_a_disk_mover_gets_its_velocity_within_two_seconds():
    """A person (disk, 150 mm) walking at 100 mm/s toward a robot standing still, and one walking
    toward a robot driving at it: a velocity pointing the right way within 2 s of the first return
    (the place it was first seen is then inside a beam's free space), with ``static_hypothesis``."""
    from sim_robot.sim import Simulator

    cases = (((0.0, 0.0, 0.0), lambda t: (0.0, 0.0, 0.0)), ((0.0, 0.0, 0.0), lambda t: (100.0 * t, 0.0, 0.0)))
    for pose0, path in cases:
        mover = {"id": "p", "radius": 150.0, "path": [[1700.0, 0.0], [-500.0, 0.0]], "speed_mm_s": 100.0,
                 "mode": "once", "start_delay_s": 0.0}
        sim = Simulator(pose=pose0, world=_sim_world([], [mover]), noise_seed=4, deadman_s=None)
        p = Perception(static_hypothesis=True)
        first = got = None
        for k in range(40):
            t = 0.1 * k
            _drive_past(p, sim, t, t, path)
            obs = p.obstacles()
            if obs and first is None:
                first = t
            if any(o.velocity is not None and o.velocity[0] < -50.0 for o in obs):
                got = t
                break
        assert first is not None and got is not None and got - first <= 2.0, (first, got)


def test_a_far_static_conflict_waits_for_the_hold_a_near_one_does_not():
    """Replan hysteresis (``far_hold_s``, off by default): a cluster far ahead that grows into the
    new path (more of the thing seen) replans at most every ``far_hold_s``; the old rule replanned
    at each growth (0.1-0.3 s apart). A conflict near the robot replans at once."""
    clock = ManualClock()
    known = Map.build([], Bounds(-500, -1500, 3500, 1500))
    per = Perception(known, static_hypothesis=True)  # the cluster stays static (no false velocity)
    rp = Replanner(known, (3000.0, 0.0), margin_mm=10.0, budget_s=1.0, far_hold_s=1.5)
    run = MissionRun("m", _line_ref(3000.0), mission_controller("smc", 200.0), (3000.0, 0.0), world=known,
                     clock=clock, perception=per, replanner=rp)

    def step(t, heading, front_mm):
        clock.set(t)
        pose = (0.0, 0.0, heading)
        run.feed_ultrasonic(t - 0.01, [None, None, front_mm, None, None])
        run.tick(RobotSample(pose, (0.0, 0.0), t - 0.01), t)

    run.tick(RobotSample((0.0, 0.0, 0.0), (0.0, 0.0), 0.0), 0.0)
    step(0.1, 0.0, 1200.0)  # a box 1270 mm ahead: on the path, replanned around
    assert run.replans == 1

    def aim(s_mm):  # a return on the new path, s_mm along it: (heading of the front beam, range)
        x, y, _, _ = run.reference.pose_at_s(s_mm)
        return math.atan2(y, x), math.hypot(x, y) - R

    h, d = aim(1150.0)
    assert d - 0.0 > rp.far_hold_mm + 100.0
    step(0.2, h, d)  # the cluster grows into the new path, far ahead
    assert run.replans == 1  # held
    assert rp.conflicts(run.reference, 0.0, (0.0, 0.0, h), per.obstacles(0.2))  # though in conflict
    for k in range(3, 16):
        step(0.1 * k, h, d)
    assert run.replans == 1
    step(0.1 + rp.far_hold_s + 0.05, h, d)  # the hold is over: planned again
    assert run.replans == 2
    h, d = aim(420.0)  # now something on the new path 420 mm ahead: at once
    assert d < rp.far_hold_mm
    step(1.8, h, d)
    assert run.replans == 3
