"""The safety layer when something walks into the robot (issue 12's last robot-at-fault contact:
seed 37 of bench/bench_dynamic.py, a robot turning on the spot with a creep of 1.3 mm/s of
translation toward a person walking into it from behind). ManualClock unit tests on
:class:`SafetyMonitor` / :class:`MissionRun`, and an offline run of that world. Units: mm, mm/s."""

from __future__ import annotations

import math

import pytest

from nav.clock import ManualClock
from nav.mission import MissionRun, RobotSample, SafetyMonitor, mission_controller
from nav.segments import Line
from nav.tracking.reference import Reference

DT = 0.02


def _ring(back=0, front=0):
    """The 8 IR values (ring order back-left, left, front-left, front, front-right, right,
    back-right, back)."""
    return [0, 0, 0, front, 0, 0, 0, back]


def _turn_ref():
    """A reference that starts with a turn on the spot (heading 0, the line goes north)."""
    return Reference([Line((0.0, 0.0), (0.0, 2000.0))], cruise_speed_mm_s=200.0, start_point=(0.0, 0.0),
                     heading=0.0)


def _run(clock, ref=None, **kw):
    ref = ref if ref is not None else _turn_ref()
    end = ref.pose_at_s(ref.length_mm)
    return MissionRun("m", ref, mission_controller("smc", 200.0), (end[0], end[1]), clock=clock,
                      safety=SafetyMonitor(), **kw)


def test_no_creep_of_translation_toward_something_behind_while_turning_on_the_spot():
    """The reference turns on the spot; the robot sits 2 mm ahead of it, so the tracking controller
    asks for a creep backward (under the 5 mm/s the monitor used to treat as "still") while the
    back sensor sees something ~5 mm behind: no translation toward it, ever (the old code let
    the creep through: 1.3 mm/s toward a person at contact)."""
    clock = ManualClock()
    run = _run(clock)
    toward = []
    for k in range(40):
        now = clock.monotonic()
        if k % 5 == 0:
            run.feed_proximity(now, _ring(back=930))  # ~5 mm behind the back sensor, still
        vl, vr = run.tick(RobotSample((2.0, 0.0, 0.0), (0.0, 0.0), now, wheels=(0.0, 0.0)), now)
        toward.append(-0.5 * (vl + vr))  # translation backward: toward it
        clock.advance(DT)
    assert max(toward) <= 1e-9, toward
    # with nothing behind the same controller does creep back (the test exercises the creep)
    clock2 = ManualClock()
    free = _run(clock2)
    back = []
    for _ in range(20):
        now = clock2.monotonic()
        vl, vr = free.tick(RobotSample((2.0, 0.0, 0.0), (0.0, 0.0), now, wheels=(0.0, 0.0)), now)
        back.append(-0.5 * (vl + vr))
        clock2.advance(DT)
    assert max(back) > 0.1


def test_a_stop_from_a_creep_ramps_the_turn_from_the_wheels_so_the_creep_ends_within_the_tick():
    """A stop while the wheels creep backward (measured (1.1, -3.9) mm/s: -1.4 mm/s) and the last
    command was a fast turn (91, -93): the new command is a turn on the spot within one tick's
    acceleration of each wheel's speed, so the translation is gone by the next tick. (Ramping from
    the last command, the wheels far from it, both accelerate alike and the creep goes on:
    seed 37's at-fault contact.)"""
    clock = ManualClock()
    run = _run(clock, _line_ref())
    run.tick(RobotSample((0.0, 0.0, 0.0), (0.0, 0.0), 0.0), 0.0)
    run.last.wheels = (91.2, -93.4)
    clock.set(DT)
    # something ahead, ~3 mm from the front sensor: a stop (the reference drives forward)
    run.feed_proximity(DT, _ring(front=970))
    ml, mr = 1.1, -3.9
    L = run.robot.wheel_distance_mm
    vl, vr = run.tick(RobotSample((0.0, 0.0, 0.0), (0.5 * (ml + mr), (mr - ml) / L), DT, wheels=(ml, mr)), DT)
    assert abs(vl + vr) < 1e-9
    step = run.robot.max_accel_mm_s2 * DT
    assert abs(vl - ml) <= step + 1e-9 and abs(vr - mr) <= step + 1e-9, (vl, vr)


def _line_ref(length=2000.0):
    return Reference([Line((0.0, 0.0), (length, 0.0))], cruise_speed_mm_s=200.0, start_point=(0.0, 0.0),
                     heading=0.0)


def _approach(run, clock, values, pose=(0.0, 0.0, 0.0), ticks=40):
    """Tick a still robot while the IR ring reads ``values[k]`` every 5 ticks (10 Hz); returns
    the commanded translations (mm/s), the robot's wheels following the command exactly."""
    out = []
    wheels = (0.0, 0.0)
    L = run.robot.wheel_distance_mm
    for k in range(ticks):
        now = clock.monotonic()
        if k % 5 == 0 and k // 5 < len(values):
            run.feed_proximity(now, values[k // 5])
        v, w = 0.5 * (wheels[0] + wheels[1]), (wheels[1] - wheels[0]) / L
        vl, vr = run.tick(RobotSample(pose, (v, w), now, wheels=wheels), now)
        out.append(0.5 * (vl + vr))
        wheels = (vl, vr)
        clock.advance(DT)
    return out


def _closing(sensor, start_mm=100.0, speed_mm_s=60.0, n=6):
    """IR rings with a return on ``sensor`` (0..7) coming nearer at ``speed_mm_s`` from ``start_mm``."""
    out = []
    for k in range(n):
        d = max(start_mm - speed_mm_s * 0.1 * k, 0.0)
        ring = [0] * 8
        ring[sensor] = int(round(1023.0 * (1.0 - d / 120.0) ** 2))
        out.append(ring)
    return out


def test_a_still_robot_gets_out_of_the_way_of_something_walking_into_it():
    """The robot waits (its reference paused by a stop) while a person walks at it at 60 mm/s:
    from behind it drives forward, away; from ahead it backs away; the move never goes toward
    the person. With both ways blocked it does not translate at all. (The old code stood still
    and let them walk into it: 19 runs of the benchmark ended ``contact``.)"""
    for sensor, sign in ((7, 1.0), (3, -1.0)):  # back, front
        clock = ManualClock()
        run = _run(clock, _line_ref())
        run.waiting = True  # no path: the robot waits for the way to clear
        vs = _approach(run, clock, _closing(sensor))
        assert max(sign * v for v in vs) >= 60.0, (sensor, vs)
        assert min(sign * v for v in vs) >= -1e-9, (sensor, vs)  # never toward it
        assert getattr(run, "evasions", 0) >= 1
    # a thing behind closing in, and something still right ahead: no way out, no translation
    clock = ManualClock()
    run = _run(clock, _line_ref())
    run.waiting = True
    rings = [[r[i] if i != 3 else 900 for i in range(8)] for r in _closing(7)]
    vs = _approach(run, clock, rings)
    assert max(abs(v) for v in vs) <= 1e-9, vs


def test_seed_37_door_world_no_robot_at_fault_contact():
    """bench/bench_dynamic.py seed 37 (a door world, 7 movers), the full pipeline offline, over the
    first 20 s: the old code braked into a turn on the spot with a creep toward a mover walking
    into it from behind (1.3 mm/s toward it at 16.7 s) after a first touch at 15.3 s. (The outcome
    depends on the whole pipeline, perception and replanning included: a change there may move
    the situation; the unit tests above pin the rules themselves.)"""
    from bench.dynamic_worlds import make_case
    from sim_robot.offline import FAULT_MM_S, OfflineConfig, run_offline

    case = make_case(37)
    res = run_offline(case.world, case.start, case.goal, "full", case.known,
                      OfflineConfig(seed=37, max_time_s=20.0), record=False)
    fault = [e for e in res.contact_events if e["robot_speed_toward_mm_s"] > FAULT_MM_S]
    assert res.contacts == 0 and not fault, res.contact_events
    # (the mover still walks into the robot while it turns on the spot at 15.3 s: not its fault)
    assert math.isfinite(res.min_clearance_mm)


def test_a_thing_beside_the_robot_is_not_evaded_one_behind_it_is():
    """A person closing in on the right side sensor: the ring's 45-degree axes do not say on which
    side of abeam it is, and a move forward or back could have a component toward it (the
    at-fault contacts of seeds 13 and 69 in first versions of the evasion, 3-4 mm/s toward it):
    no translation. One closing in on the back-right sensor (within ~67 degrees of the back):
    forward, away from it."""
    clock = ManualClock()
    run = _run(clock, _line_ref())
    run.waiting = True
    vs = _approach(run, clock, _closing(5))
    assert max(abs(v) for v in vs) <= 1e-9, vs
    clock = ManualClock()
    run = _run(clock, _line_ref())
    run.waiting = True
    vs = _approach(run, clock, _closing(6))
    assert max(vs) >= 60.0 and min(vs) >= -1e-9, vs


def test_no_evasion_backward_into_a_known_wall_the_ring_does_not_see():
    """Something walks at the robot from ahead; a wall of the known map is 10 mm behind it, where
    the back IR sensors see nothing (a corner between their axes): it does not back into it."""
    from nav.world import Bounds, Map, PolygonObstacle

    wall = PolygonObstacle("wall", ((-200.0, -300.0), (-81.0, -300.0), (-81.0, 300.0), (-200.0, 300.0)))
    known = Map.build([wall], Bounds(-1000.0, -1000.0, 3000.0, 1000.0))
    clock = ManualClock()
    run = _run(clock, _line_ref(), world=known)
    run.waiting = True
    vs = _approach(run, clock, _closing(3))
    assert min(vs) >= -1e-9, vs


def test_a_rim_turning_into_something_close_beside_the_robot_is_stopped():
    """Driving forward while turning right, with something a few millimetres off the right
    sensor (or 45 mm off the front-right one): the straight corridor (turned at most 20 degrees)
    saw nothing in the way, but the rim sweeps into it along the arc (seed 34 after the evasion
    changed its run: 17 mm/s into a mover standing beside the robot). Turning left, away: free."""
    for sensor, value, v, w in ((5, 950, 100.0, -2.0), (4, 400, 150.0, -1.6)):
        sm = SafetyMonitor(corridor_margin_mm=5.0)  # the bench's margin (10 mm) gives 5 mm
        ring = [0] * 8
        ring[sensor] = value
        sm.add_proximity(0.0, ring)
        assert sm.check(0.0, v, w).zone == "stop", (sensor, value)
        assert sm.check(0.0, v, -w).zone != "stop", (sensor, value)


def _front_right(mm: float) -> list[int]:
    """The 8 IR values with the front-right sensor (-45 degrees) seeing something ``mm`` from it
    (the simulator's model, docs/khepera-iv.md: 1023 (1 - d/120)^2)."""
    vals = [0] * 8
    vals[4] = int(round(1023 * (1.0 - mm / 120.0) ** 2))
    return vals


def test_a_return_that_falls_between_two_ir_axes_is_remembered_and_still_stops_the_robot():
    """The ring's axes are 45 degrees apart: a box corner seen by the front-right sensor leaves
    its beam when the robot turns 15 degrees left, and no axis sees it then (bench seed 112: the
    robot drove into such a corner at 46 mm/s). The monitor keeps the return where it was, moved
    by the robot's own motion, so driving ahead toward it is still a stop (the old code, with
    only the newest reading, said free)."""
    sm = SafetyMonitor()
    sm.advance(0.0, 0.0, 0.0)
    sm.add_proximity(0.0, _front_right(10.0))
    sm.advance(0.1, 0.0, math.radians(150.0))  # 0.1 s turning on the spot: +15 degrees
    sm.add_proximity(0.1, [0] * 8)  # the corner now at -60 degrees: on no axis
    assert sm.returns(0.1) == []
    (b, d), = sm.remembered(0.1)
    assert math.degrees(b) == pytest.approx(-60.0, abs=0.5) and d == pytest.approx(10.0, abs=1.0)
    verdict = sm.check(0.1, 100.0, 0.0)
    assert verdict.zone == "stop" and "remembered" in (verdict.reason or "")
    # backing away from it is free
    assert sm.check(0.1, -100.0, 0.0).zone != "stop"


def test_a_remembered_return_is_forgotten_when_an_axis_sees_through_where_it_was():
    """A return that an IR axis now passes through (within 12 degrees of it, the axis seeing
    nothing there) moved away: forgotten, so it does not hold the robot (and after ``memory_s``
    every remembered return is forgotten)."""
    sm = SafetyMonitor()
    sm.advance(0.0, 0.0, 0.0)
    sm.add_proximity(0.0, _front_right(10.0))
    sm.advance(0.1, 0.0, math.radians(50.0))  # +5 degrees: still nearly on the front-right axis
    sm.add_proximity(0.1, [0] * 8)  # which sees nothing there now
    assert sm.remembered(0.1) == [] and sm.check(0.1, 100.0, 0.0).zone != "stop"
    sm2 = SafetyMonitor()
    sm2.advance(0.0, 0.0, 0.0)
    sm2.add_proximity(0.0, _front_right(10.0))
    sm2.advance(0.1, 0.0, math.radians(150.0))
    sm2.add_proximity(0.1, [0] * 8)
    sm2.advance(0.1 + sm2.memory_s + 0.05, 0.0, 0.0)
    sm2.add_proximity(0.1 + sm2.memory_s + 0.05, [0] * 8)
    assert sm2.remembered(0.1 + sm2.memory_s + 0.05) == []
