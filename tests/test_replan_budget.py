"""Replanning speed (issue 12, "replan latency p99 below one control period"): what was changed to
make a replanning cheaper must give the same answers, and a replanning that runs out of its
budget must not stop the robot as if no path existed. ManualClock, no processes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import LineString, Point as ShapelyPoint

from nav.errors import NoPath
from nav.geometry import first_hit
from nav.planning import AUTO_FIRST_MAX_TURNS, make_planner, plan
from nav.world import Bounds, CircleObstacle, Map, PolygonObstacle
from tests.test_replan_offtick import _drive, _run

WALLS = (PolygonObstacle("wall-s", ((2000.0, 0.0), (2100.0, 0.0), (2100.0, 1250.0), (2000.0, 1250.0))),
         PolygonObstacle("wall-n", ((2000.0, 1750.0), (2100.0, 1750.0), (2100.0, 3000.0), (2000.0, 3000.0))))


def _sensed_door_map(seed: int, n: int) -> Map:
    rng = np.random.default_rng(seed)
    circles = [CircleObstacle(f"s{k}", (float(rng.uniform(300, 4700)), float(rng.uniform(300, 2700))),
                              float(rng.uniform(60, 180))) for k in range(n)]
    return Map.build((*WALLS, *circles), Bounds(0, 0, 5000, 3000))


def test_map_clearance_in_one_call_is_the_obstacle_by_obstacle_figure():
    # the vectorised clearance (one shapely call) against the per-obstacle loop it replaced, for
    # points outside, on and inside polygons and circles, with and without a reach
    for seed in range(5):
        w = _sensed_door_map(seed, 25)
        rng = np.random.default_rng(100 + seed)
        pts = [tuple(p) for p in rng.uniform((0, 0), (5000, 3000), size=(60, 2))]
        pts += [(2050.0, 600.0), (2000.0, 1250.0), w.obstacles[3].center]  # in a wall, on its corner, a centre
        for p in pts:
            g = ShapelyPoint(p)
            for reach in (1e9, 300.0):
                idx = w.candidates(g, 70.0 + reach) if reach < 1e9 else range(len(w.obstacles))
                best, best_id = math.inf, None
                for i in idx:
                    d = w.obstacle_distance(int(i), g) - 70.0
                    if d < best:
                        best, best_id = d, w.obstacles[int(i)].id
                assert w.clearance(g, 70.0, reach=reach) == (best, best_id)


def test_first_hit_in_one_call_is_the_obstacle_by_obstacle_answer():
    def old_first_hit(world, a, b, radius):
        line = LineString([a, b]) if a != b else ShapelyPoint(a)
        best_t, best_i = math.inf, None
        dx, dy = b[0] - a[0], b[1] - a[1]
        L2 = dx * dx + dy * dy
        for i in world.candidates(line, radius):
            i = int(i)
            if world.obstacle_distance(i, line) >= radius:
                continue
            ob = world.obstacles[i]
            if isinstance(ob, CircleObstacle):
                R = ob.radius + radius
                fx, fy = a[0] - ob.center[0], a[1] - ob.center[1]
                B, C = fx * dx + fy * dy, fx * fx + fy * fy - R * R
                t = 0.0 if L2 == 0.0 else max((-B - math.sqrt(max(B * B - L2 * C, 0.0))) / L2, 0.0)
            else:
                from nav.geometry import _capsule_entry
                t = _capsule_entry(a[0], a[1], dx, dy, np.asarray(ob.points, dtype=float), radius)
                t = t if math.isfinite(t) else 0.0
            if t < best_t:
                best_t, best_i = t, i
        return best_i

    for seed in range(5):
        w = _sensed_door_map(seed, 20)
        rng = np.random.default_rng(200 + seed)
        for a, b in zip(rng.uniform((0, 0), (5000, 3000), size=(80, 2)), rng.uniform((0, 0), (5000, 3000), size=(80, 2))):
            a, b = (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))
            for pair in ((a, b), (a, a)):
                assert first_hit(w, *pair, 80.0) == old_first_hit(w, *pair, 80.0)


def test_the_paper_strategy_can_be_bounded_in_turning_points():
    w = _sensed_door_map(1, 12)
    fs = make_planner("free_segments", w, max_turning_points=1)
    with pytest.raises(NoPath) as e:
        fs.compute((300.0, 1500.0), (4700.0, 1500.0))
    assert e.value.reason == "no_progress" and "most allowed" in str(e.value)
    with pytest.raises(ValueError):
        make_planner("turning_point", w, max_turning_points=0)


def test_auto_with_the_bounded_paper_strategy_finds_the_same_paths_or_the_exact_ones():
    # auto caps its paper strategy at AUTO_FIRST_MAX_TURNS turning points: where the paper
    # strategy's own path has fewer, auto's answer is that path; otherwise the exact planner's
    found_paper = 0
    for seed in range(12):
        w = _sensed_door_map(seed, 14)
        s, g = (150.0, 1500.0), (4850.0, 1500.0)
        res = plan(w, s, g, "auto")
        paper = plan(w, s, g, "free_segments")
        if paper.ok and len(paper.turning_points) <= AUTO_FIRST_MAX_TURNS:
            found_paper += 1
            assert res.strategy == "free_segments" and res.segments == paper.segments
        elif res.ok:
            assert res.strategy == "optimal" and res.segments == plan(w, s, g, "optimal").segments
        assert res.ok == plan(w, s, g, "optimal").ok
    assert found_paper >= 1


def test_a_replanning_over_its_budget_keeps_the_current_path_and_tries_again():
    run, clock = _run()
    run.replanner.budget_s = 1e-9  # every planning runs out of time at once: too_complex
    _drive(run, clock, 30)
    ref = run.reference
    _drive(run, clock, 1, seen_at=clock.monotonic())  # the box 1 m ahead: a conflict, a replanning
    assert run.replans == 0 and run.replans_over_budget == 1
    assert not run.waiting and run.reference is ref  # still driving the current path
    assert run.last.refstate.v > 0.0
    # the next fresh readings try again; after over_budget_retries in a row it waits as for no path
    for _ in range(10):
        _drive(run, clock, 5, seen_at=clock.monotonic())
        if run.waiting:
            break
    assert run.replans_over_budget == run.over_budget_retries and run.waiting
    assert "too_complex" in run._block_reason
    # with a budget again, the next replanning finds the way round and drives on
    run.replanner.budget_s = 2.0
    for _ in range(40):
        _drive(run, clock, 5, seen_at=clock.monotonic())
        if run.replans:
            break
    assert run.replans == 1 and not run.waiting and run._over_budget_run == 0


def test_the_latency_of_a_replanning_after_an_over_budget_one_counts_from_the_first_trigger():
    # a replanning that ran out of time answered nothing: the reaction to the first sample that
    # asked for it is only complete when a later one gets a path, so the latency counts from it
    run, clock = _run()
    run.replanner.budget_s = 1e-9
    _drive(run, clock, 30)
    first = clock.monotonic()
    _drive(run, clock, 1, seen_at=first)
    assert run.replans == 0 and run.replans_over_budget == 1
    run.replanner.budget_s = 2.0
    for _ in range(40):
        _drive(run, clock, 5, seen_at=clock.monotonic())
        if run.replans:
            break
    assert run.replans == 1 and run.replan_latencies_ms
    # the path came at a later reading (min_interval_s after the first try at the earliest): the
    # latency spans both, not only the last reading's age plus its tick
    assert run.replan_latencies_ms[-1] >= run.replanner.min_interval_s * 1e3
