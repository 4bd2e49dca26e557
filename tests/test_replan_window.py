"""The replanning's window (issue 12, replan latency): :class:`nav.mission.Replanner` plans first
around the sensed circles within an ellipse about the robot and the goal; the path is handed out
only when no longer than the ellipse's bound (it then keeps the margin from the circles left
out), else it plans again around every circle. Also the speed profile's corner dwells and the
hull's pre-filter give the same results as the plain loops they replace."""

from __future__ import annotations

import math

import numpy as np

from nav.geometry import convex_hull_ccw
from nav.mission import Replanner
from nav.perception import SensedObstacle
from nav.planning import path_clearance
from nav.robot import KHEPERA_IV
from nav.segments import sample
from nav.world import Bounds, CircleObstacle, Map, PolygonObstacle

MARGIN = 10.0


def _ob(i, c, r):
    return SensedObstacle(f"s{i}", c, r, None, 0.0, 0.0, 5)


def _clearance(world, segments):
    return path_clearance(world, KHEPERA_IV, np.asarray(sample(segments, 5.0), dtype=float))[0]


def test_a_circle_far_behind_the_robot_is_left_out_and_the_path_is_the_same():
    known = Map.build([], Bounds(-3000, -2000, 3000, 2000))
    sensed = [_ob(0, (500.0, 30.0), 120.0), _ob(1, (-2500.0, 0.0), 150.0)]
    win = Replanner(known, (1500.0, 0.0), margin_mm=MARGIN, budget_s=2.0)
    full = Replanner(known, (1500.0, 0.0), margin_mm=MARGIN, window_factor=None, budget_s=2.0)
    a = win.replan((0.0, 0.0, 0.0), sensed)
    b = full.replan((0.0, 0.0, 0.0), sensed)
    assert win.windowed == 1 and win.window_misses == 0 and full.windowed == 0
    assert a.ok and b.ok
    assert a.document["segments"] == b.document["segments"]
    assert len(a.circles) == 2  # every circle is reported (and published)


def test_a_path_longer_than_the_window_is_planned_again_around_everything():
    # a long wall between robot and goal: the way round its short (upper) end is through a gap
    # that a sensed circle outside the window closes; the path must not squeeze through it
    wall = PolygonObstacle("wall", ((480.0, -2600.0), (520.0, -2600.0), (520.0, 2000.0), (480.0, 2000.0)))
    known = Map.build([wall], Bounds(-1000, -3000, 2000, 3000))
    sensed = [_ob(0, (500.0, 2250.0), 140.0)]
    rp = Replanner(known, (1000.0, 0.0), margin_mm=MARGIN, budget_s=2.0)
    r = rp.replan((0.0, 0.0, 0.0), sensed)
    assert rp.windowed == 1 and rp.window_misses == 1
    assert r.ok
    everything = Map.build([wall, *r.circles], known.bounds)
    assert _clearance(everything, r.reference.pieces) >= MARGIN - 0.1


def test_no_path_inside_the_window_means_no_path():
    # the goal walled in by known walls: no path around fewer obstacles, so none around more
    box = [PolygonObstacle("n", ((900.0, 300.0), (1700.0, 300.0), (1700.0, 340.0), (900.0, 340.0))),
           PolygonObstacle("s", ((900.0, -340.0), (1700.0, -340.0), (1700.0, -300.0), (900.0, -300.0))),
           PolygonObstacle("e", ((1660.0, -340.0), (1700.0, -340.0), (1700.0, 340.0), (1660.0, 340.0))),
           PolygonObstacle("w", ((900.0, -340.0), (940.0, -340.0), (940.0, 340.0), (900.0, 340.0)))]
    known = Map.build(box, Bounds(-3000, -2000, 3000, 2000))
    rp = Replanner(known, (1300.0, 0.0), margin_mm=MARGIN, budget_s=2.0)
    r = rp.replan((0.0, 0.0, 0.0), [_ob(0, (-2500.0, 0.0), 150.0)])
    assert rp.windowed == 1 and not r.ok and r.reference is None


def _hull_loop(points):
    pts = np.unique(np.round(points, 9), axis=0)
    if len(pts) <= 2:
        return pts

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for q in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 0:
            lower.pop()
        lower.append(tuple(q))
    for q in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 0:
            upper.pop()
        upper.append(tuple(q))
    return np.array(lower[:-1] + upper[:-1], dtype=float)


def test_the_hull_prefilter_gives_the_same_hull():
    rng = np.random.default_rng(7)
    for k in range(300):
        if k % 3 == 0:
            pts = rng.uniform(-1000, 1000, (int(rng.integers(3, 200)), 2))
        elif k % 3 == 1:
            pts = np.round(rng.uniform(-4, 4, (int(rng.integers(3, 80)), 2)))  # duplicates, collinear
        else:
            rows = []
            for _ in range(int(rng.integers(1, 8))):
                c, r, n = rng.uniform(0, 800, 2), rng.uniform(20, 300), int(rng.integers(8, 64))
                a = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
                rows.append(np.column_stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a)]))
            pts = np.vstack(rows)
        assert np.array_equal(convex_hull_ccw(pts), _hull_loop(pts))


def test_corner_dwells_in_the_speed_profile():
    from nav.planning import plan
    from nav.tracking.reference import Reference

    w = Map.build([CircleObstacle("a", (800.0, 0.0), 200.0)])
    res = plan(w, (0.0, 0.0), (1600.0, 0.0), "turning_point")
    ref = Reference(res.segments, start_point=(0.0, 0.0), heading=math.pi)  # facing away: turn first
    assert ref._dwell[0] and ref._v[1] == 0.0 and ref._s[0] == ref._s[1]
    assert ref._dwell_turn[0] != 0.0
    assert len(ref._s) == len(ref._t) == len(ref._dwell) + 1 == len(ref._piece_of) + 1
    assert np.all(np.diff(ref._t) >= 0.0) and np.all(np.diff(ref._s) >= 0.0)
    # the dwell lasts the turn at the corner rate
    assert math.isclose(ref._t[1] - ref._t[0], abs(ref._dwell_turn[0]) / ref.turn_rate)
