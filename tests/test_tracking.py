"""Tracking: the reference (speed profile, arcs, headings), the SMC and Kanayama math, the closed
loop on hand-made paths and on the paper's scenarios (section 5.3), plots. Units: mm, s, rad."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nav.kinematics import unicycle_to_wheels, wrap_angle
from nav.robot import KHEPERA_IV, Robot
from nav.segments import Arc, Line
from nav.tracking import (
    Command,
    KanayamaController,
    Reference,
    RefState,
    SimResult,
    SlidingModeController,
    SMCParams,
    make_controller,
    sat,
    simulate,
    step,
    tracking_error,
)
from nav.tracking.smc import guard_denominator
from nav.world import Map

PAPER_START = (200.0, 0.0, math.pi / 4)
EMPTY = Map.build([])


# -- helpers ---------------------------------------------------------------------------------
def turn(p, heading, radius, sweep):
    """An arc leaving point ``p`` tangentially at ``heading``, turning by ``sweep`` (signed)."""
    sgn = 1.0 if sweep >= 0 else -1.0
    c = (p[0] - sgn * radius * math.sin(heading), p[1] + sgn * radius * math.cos(heading))
    a0 = math.atan2(p[1] - c[1], p[0] - c[0])
    return Arc(c, radius, a0, sweep)


def lines_and_arcs(start, heading, spec):
    """A tangent-joined path from a list of ("L", length) and ("A", radius, sweep)."""
    segs, p, h = [], start, heading
    for item in spec:
        if item[0] == "L":
            e = (p[0] + item[1] * math.cos(h), p[1] + item[1] * math.sin(h))
            segs.append(Line(p, e))
            p = e
        else:
            a = turn(p, h, item[1], item[2])
            segs.append(a)
            p = a.end_point
            h = a.heading_at(a.length)
    return segs


ZIGZAG = lines_and_arcs(
    (0.0, 0.0), 0.0,
    [("L", 400), ("A", 80.4, 2.3), ("L", 400), ("A", 80.4, -2.3), ("L", 300), ("A", 300, 3.5), ("L", 400)],
)


def dense(ref: Reference, n: int = 4000):
    ts = np.linspace(0.0, ref.duration_s, n)
    return ts, [ref.sample(float(t)) for t in ts]


# -- reference -------------------------------------------------------------------------------
def test_straight_line_is_a_trapezoid():
    ref = Reference([Line((0.0, 0.0), (1000.0, 0.0))], cruise_speed_mm_s=200.0, accel_mm_s2=300.0)
    assert ref.length_mm == pytest.approx(1000.0)
    # trapezoid: cruise L/v, plus v/a for the two ramps
    assert ref.duration_s == pytest.approx(1000.0 / 200.0 + 200.0 / 300.0, rel=1e-3)
    ts, rs = dense(ref)
    v = np.array([r.v for r in rs])
    s = np.array([r.s for r in rs])
    assert v[0] == 0.0 and rs[-1].v == 0.0 and rs[-1].done and not rs[0].done
    assert v.max() == pytest.approx(200.0) and v.max() <= 200.0 + 1e-9
    assert np.all(np.abs([r.v_dot for r in rs]) <= 300.0 + 1e-6)
    # v is the derivative of s, v_dot that of v
    dt = ts[1] - ts[0]
    assert np.allclose(np.diff(s) / dt, 0.5 * (v[1:] + v[:-1]), atol=0.5)
    assert np.all(np.abs(np.diff(v) / dt) <= 300.0 + 1e-6)
    assert s[-1] == pytest.approx(1000.0) and np.all(np.diff(s) >= -1e-12)
    end = ref.sample(ref.duration_s + 10.0)
    assert (end.x, end.y, end.v, end.w, end.done) == (pytest.approx(1000.0), pytest.approx(0.0), 0.0, 0.0, True)


def test_short_path_is_a_triangle():
    ref = Reference([Line((0.0, 0.0), (60.0, 0.0))], cruise_speed_mm_s=500.0, accel_mm_s2=300.0)
    vmax = max(r.v for r in dense(ref)[1])
    assert vmax == pytest.approx(math.sqrt(300.0 * 60.0), rel=1e-2)  # peak at half way
    assert ref.duration_s == pytest.approx(2.0 * math.sqrt(60.0 / 300.0), rel=1e-3)


def test_arcs_w_sign_and_wheel_limit():
    R = 80.4
    robot = KHEPERA_IV
    for sweep in (1.5, -1.5):
        segs = lines_and_arcs((0.0, 0.0), 0.3, [("L", 1000), ("A", R, sweep), ("L", 1000)])
        ref = Reference(segs, cruise_speed_mm_s=700.0, accel_mm_s2=500.0, robot=robot, wheel_headroom=0.8)
        _, rs = dense(ref, 6000)
        on_arc = [r for r in rs if 1000.0 + 1.0 < r.s < 1000.0 + R * 1.5 - 1.0]
        assert on_arc
        for r in on_arc:
            assert r.w == pytest.approx(math.copysign(r.v / R, sweep), rel=1e-9, abs=1e-12)
            vl, vr = unicycle_to_wheels(r.v, r.w, robot.wheel_distance_mm)
            assert max(abs(vl), abs(vr)) <= 0.8 * robot.max_wheel_speed_mm_s + 1e-6
        # the arc's limit binds: slower than the cruise speed there
        assert max(r.v for r in on_arc) == pytest.approx(800.0 / (1.0 + robot.wheel_distance_mm / (2 * R)), rel=1e-6)
        assert max(r.v for r in rs) == pytest.approx(700.0)
        assert all(r.w == 0.0 for r in rs if r.s < 999.0 or r.s > 1000.0 + R * 1.5 + 1.0)
        assert all(abs(r.v_dot) <= 500.0 + 1e-6 for r in rs)


def test_max_w_limit():
    segs = lines_and_arcs((0.0, 0.0), 0.0, [("L", 300), ("A", 100.0, 2.0), ("L", 300)])
    ref = Reference(segs, cruise_speed_mm_s=400.0, max_w_rad_s=1.0)
    assert max(abs(r.w) for r in dense(ref)[1]) <= 1.0 + 1e-9


def test_heading_is_continuous_and_matches_the_path():
    ref = Reference(ZIGZAG)
    _, rs = dense(ref, 8000)
    th = np.array([r.theta for r in rs])
    assert np.max(np.abs(np.diff(th))) < 0.05  # no 2 pi jumps
    for r in rs[::200]:
        x, y, h, _ = ref.pose_at_s(r.s)
        assert (r.x, r.y) == (pytest.approx(x), pytest.approx(y))
        assert wrap_angle(r.theta - h) == pytest.approx(0.0, abs=1e-9)
    end = ZIGZAG[-1].end_point
    assert (rs[-1].x, rs[-1].y) == (pytest.approx(end[0]), pytest.approx(end[1]))
    assert ref.length_mm == pytest.approx(sum(p.length for p in ZIGZAG))


@settings(max_examples=25, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.tuples(st.just("L"), st.floats(0.0, 800.0)),
            st.tuples(st.just("A"), st.floats(20.0, 600.0), st.floats(-3.0, 3.0)),
        ),
        min_size=1,
        max_size=6,
    ),
    st.floats(50.0, 900.0),
    st.floats(50.0, 1000.0),
)
def test_profile_properties(spec, vc, amax):
    segs = lines_and_arcs((0.0, 0.0), 0.0, spec)
    ref = Reference(segs, cruise_speed_mm_s=vc, accel_mm_s2=amax)
    assert ref.length_mm == pytest.approx(sum(p.length for p in segs), abs=1e-6)
    a = min(amax, KHEPERA_IV.max_accel_mm_s2)
    if ref.length_mm == 0.0:
        assert ref.duration_s == 0.0 and ref.sample(0.0).done
        return
    _, rs = dense(ref, 800)
    assert rs[0].v == 0.0 and rs[-1].v == 0.0 and rs[-1].done
    assert rs[-1].s == pytest.approx(ref.length_mm)
    L = KHEPERA_IV.wheel_distance_mm
    for r in rs:
        assert 0.0 <= r.v <= min(vc, 800.0) + 1e-6
        assert abs(r.v_dot) <= a + 1e-6
        assert max(abs(r.v - L * r.w / 2), abs(r.v + L * r.w / 2)) <= 800.0 + 1e-6


def test_zero_length_pieces_and_single_point():
    segs = [Line((0.0, 0.0), (0.0, 0.0)), Line((0.0, 0.0), (500.0, 0.0)), Arc((500.0, 50.0), 50.0, -math.pi / 2, 0.0),
            Line((500.0, 0.0), (900.0, 0.0))]
    ref = Reference(segs)
    assert len(ref.pieces) == 2 and ref.length_mm == pytest.approx(900.0)
    assert ref.start_heading == 0.0
    # the tangent joint is no corner: the speed does not drop there
    assert ref.speed_at_s(500.0) == pytest.approx(200.0)
    pt = Reference([], start_point=(10.0, 20.0), heading=1.0)
    assert pt.duration_s == 0.0 and pt.length_mm == 0.0
    r = pt.sample(0.0)
    assert (r.x, r.y, r.theta, r.v, r.w, r.done) == (10.0, 20.0, 1.0, 0.0, 0.0, True)
    assert Reference([Line((3.0, 4.0), (3.0, 4.0))]).sample(1.0).done
    with pytest.raises(ValueError):
        Reference([])


def test_corner_stops_and_turns_on_the_spot():
    ref = Reference([Line((0.0, 0.0), (500.0, 0.0)), Line((500.0, 0.0), (500.0, 500.0))])
    assert ref.speed_at_s(500.0) == 0.0
    _, rs = dense(ref, 4000)
    turning = [r for r in rs if r.v == 0.0 and 0.0 < r.s < 1000.0]
    assert turning and all(r.w > 0.0 for r in turning) and all(r.s == 500.0 for r in turning)
    th = np.array([r.theta for r in rs])
    assert np.max(np.abs(np.diff(th))) < 0.01 and th[-1] == pytest.approx(math.pi / 2)
    res = simulate([Line((0.0, 0.0), (500.0, 0.0)), Line((500.0, 0.0), (500.0, 500.0))], EMPTY, (0.0, 0.0, 0.0))
    assert res.reached and res.max_lateral_error_mm < 2.0


def test_nearest_s():
    ref = Reference(ZIGZAG)
    for s in (0.0, 123.0, 450.0, 700.0, 1500.0, ref.length_mm - 1.0):
        x, y, h, _ = ref.pose_at_s(s)
        # a point 20 mm to the side of the path projects back onto s
        px, py = x - 20.0 * math.sin(h), y + 20.0 * math.cos(h)
        assert ref.nearest_s(px, py, hint=s) == pytest.approx(s, abs=1e-6)
        assert ref.nearest_s(x, y) == pytest.approx(s, abs=1e-6)
    assert ref.nearest_s(-500.0, 0.0) == 0.0
    end = ZIGZAG[-1].end_point
    assert ref.nearest_s(end[0] + 300.0 * math.cos(ref.final_heading), end[1] + 300.0 * math.sin(ref.final_heading)) \
        == pytest.approx(ref.length_mm)
    assert ref.distance_remaining(100.0) == pytest.approx(ref.length_mm - 100.0)


def test_time_at_s_inverts_sample():
    for segs in (ZIGZAG, [Line((0.0, 0.0), (500.0, 0.0)), Line((500.0, 0.0), (500.0, 500.0))]):
        ref = Reference(segs)
        for t in np.linspace(0.0, ref.duration_s, 37):
            r = ref.sample(float(t))
            t2 = ref.time_at_s(r.s)
            assert ref.sample(t2).s == pytest.approx(r.s, abs=1e-6)
            assert t2 <= t + 1e-9


# -- controller math -------------------------------------------------------------------------
def ref_state(x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0, v_dot=0.0):
    return RefState(x, y, theta, v, w, v_dot, 0.0, False)


def test_tracking_error_equation_4():
    assert tracking_error((0.0, 0.0, 0.0), ref_state(10.0, 5.0, 0.5)) == pytest.approx((10.0, 5.0, 0.5))
    # robot facing +y: a point ahead on +y is x_e > 0, a point on +x is to its right (y_e < 0)
    assert tracking_error((0.0, 0.0, math.pi / 2), ref_state(0.0, 10.0, math.pi / 2)) == pytest.approx((10.0, 0.0, 0.0))
    assert tracking_error((0.0, 0.0, math.pi / 2), ref_state(10.0, 0.0, 0.0)) == pytest.approx((0.0, -10.0, -math.pi / 2))
    x, y, th = 100.0, -50.0, 2.0
    xr, yr, thr = 130.0, 10.0, -2.5
    xe, ye, the = tracking_error((x, y, th), ref_state(xr, yr, thr))
    assert xe == pytest.approx(math.cos(th) * (xr - x) + math.sin(th) * (yr - y))
    assert ye == pytest.approx(-math.sin(th) * (xr - x) + math.cos(th) * (yr - y))
    assert the == pytest.approx(wrap_angle(thr - th)) and -math.pi < the <= math.pi
    assert the == pytest.approx(-4.5 + 2 * math.pi)


def test_sat_equation_8():
    assert sat(0.5, 2.0) == 0.25
    assert sat(-1.0, 2.0) == -0.5
    assert sat(2.0, 2.0) == 1.0
    assert sat(7.0, 2.0) == 1.0 and sat(-7.0, 2.0) == -1.0
    assert sat(0.0, 0.1) == 0.0


def test_denominator_guard():
    assert guard_denominator(0.5, 0.2) == 0.5
    assert guard_denominator(-0.5, 0.2) == -0.5
    assert guard_denominator(0.05, 0.2) == 0.2
    assert guard_denominator(-0.05, 0.2) == -0.2
    assert guard_denominator(0.0, 0.2) == 0.2
    # in the controller: x_e = -1 / a_y makes 1 + a_y x_e vanish; the command stays finite
    p = SMCParams()
    c = SlidingModeController(p)
    v_r, ye = 200.0, 3.0
    u = p.k0 * v_r * ye
    a_y = p.k0 * v_r / (1 + u * u)
    xe = -1.0 / a_y
    cmd = c.compute_command((-xe, -ye, 0.0), (0.0, 0.0), ref_state(0.0, 0.0, 0.1, v_r, 0.0))
    assert cmd.xe == pytest.approx(xe) and cmd.ye == pytest.approx(ye)
    assert all(math.isfinite(getattr(cmd, k)) for k in ("v", "w", "vl", "vr"))


def test_smc_on_track_gives_the_feedforward():
    c = SlidingModeController()
    cmd = c.compute_command((100.0, 50.0, 0.7), (0.0, 0.0), ref_state(100.0, 50.0, 0.7, v=200.0, w=1.2, v_dot=100.0))
    assert isinstance(cmd, Command)
    assert (cmd.v, cmd.w) == (pytest.approx(200.0), pytest.approx(1.2))
    assert (cmd.xe, cmd.ye, cmd.thetae, cmd.s1, cmd.s2) == pytest.approx((0.0, 0.0, 0.0, 0.0, 0.0))
    assert (cmd.vl, cmd.vr) == pytest.approx(unicycle_to_wheels(200.0, 1.2, KHEPERA_IV.wheel_distance_mm))
    assert not cmd.saturated


@pytest.mark.parametrize(
    "pose,ref",
    [
        ((0.0, 0.0, 0.0), ref_state(5.0, 3.0, 0.1, v=200.0, w=0.5, v_dot=50.0)),
        ((10.0, -20.0, 1.0), ref_state(0.0, 0.0, 1.2, v=150.0, w=-1.0, v_dot=-100.0)),
        ((0.0, 0.0, 0.3), ref_state(-4.0, 30.0, 0.0, v=300.0, w=0.0, v_dot=0.0)),
        ((0.0, 0.0, 0.0), ref_state(15.0, -2.0, -0.05, v=0.0, w=0.0, v_dot=200.0)),
    ],
)
def test_smc_realises_the_reaching_law(pose, ref):
    """With the commanded (v, w) in the error dynamics, s' = -Q sat(s) - P s (eqs. (7)-(10))."""
    p = SMCParams()
    c = SlidingModeController(p, robot=Robot(max_wheel_speed_mm_s=1e6))  # no saturation here
    cmd = c.compute_command(pose, (0.0, 0.0), ref)
    assert not cmd.saturated
    xe, ye, the = cmd.xe, cmd.ye, cmd.thetae
    v, w = cmd.v, cmd.w
    xe_dot = ye * w - v + ref.v * math.cos(the)
    ye_dot = -xe * w + ref.v * math.sin(the)
    the_dot = ref.w - w
    u = p.k0 * ref.v * ye
    D = 1 + u * u
    s2_dot = the_dot + (p.k0 * ye / D) * ref.v_dot + (p.k0 * ref.v / D) * ye_dot
    assert cmd.s1 == pytest.approx(xe) and cmd.s2 == pytest.approx(the + math.atan(u))
    assert xe_dot == pytest.approx(-p.Q1 * sat(cmd.s1, p.xi1) - p.P1 * cmd.s1, abs=1e-9)
    assert s2_dot == pytest.approx(-p.Q2 * sat(cmd.s2, p.xi2) - p.P2 * cmd.s2, abs=1e-9)


def test_wheel_saturation_keeps_the_ratio():
    robot = Robot(max_wheel_speed_mm_s=300.0)
    c = SlidingModeController(robot=robot)
    pose, ref = (0.0, 0.0, 0.0), ref_state(400.0, 200.0, 1.0, v=250.0, w=1.0)
    raw = SlidingModeController(robot=Robot(max_wheel_speed_mm_s=1e6)).compute_command(pose, (0.0, 0.0), ref)
    cmd = c.compute_command(pose, (0.0, 0.0), ref)
    assert cmd.saturated and not raw.saturated
    assert max(abs(cmd.vl), abs(cmd.vr)) == pytest.approx(300.0)
    assert cmd.vl / cmd.vr == pytest.approx(raw.vl / raw.vr)
    assert (cmd.vl, cmd.vr) == pytest.approx(unicycle_to_wheels(cmd.v, cmd.w, robot.wheel_distance_mm))
    k = KanayamaController(robot=robot).compute_command(pose, (0.0, 0.0), ref)
    assert max(abs(k.vl), abs(k.vr)) <= 300.0 + 1e-9


def test_kanayama_law():
    c = KanayamaController(Kx=2.0, Ky=1e-4, Ktheta=0.01)
    ref = ref_state(10.0, 5.0, 0.2, v=200.0, w=0.5)
    cmd = c.compute_command((0.0, 0.0, 0.0), (0.0, 0.0), ref)
    assert cmd.v == pytest.approx(200.0 * math.cos(0.2) + 2.0 * 10.0)
    assert cmd.w == pytest.approx(0.5 + 200.0 * (1e-4 * 5.0 + 0.01 * math.sin(0.2)))
    assert (cmd.s1, cmd.s2) == (0.0, 0.0)


def test_controller_factory_and_params():
    assert isinstance(make_controller("smc"), SlidingModeController)
    assert isinstance(make_controller("kanayama"), KanayamaController)
    c = SlidingModeController(k0=1e-4)
    assert make_controller(c) is c and c.params.k0 == 1e-4
    with pytest.raises(ValueError):
        make_controller("pid")
    with pytest.raises(ValueError):
        SMCParams(xi1=0.0)
    ref = Reference([Line((0.0, 0.0), (100.0, 0.0))])
    r, cmd = step(c, ref, 0.5, (0.0, 0.0, 0.0))
    assert r == ref.sample(0.5) and cmd == c.compute_command((0.0, 0.0, 0.0), (0.0, 0.0), r)


# -- closed loop -----------------------------------------------------------------------------
def assert_converges(res: SimResult, tol_mm: float = 10.0):
    assert res.reached, res
    assert res.final_error_mm < tol_mm
    n = len(res.t)
    head, tail = slice(0, max(1, n // 5)), slice(int(0.8 * n), n)
    # the tail may hold a small transient where a line meets an arc (a curvature step); 2 mm floor
    assert np.max(np.abs(res.ye[tail])) <= max(0.5 * np.max(np.abs(res.ye[head])), 2.0)
    assert abs(res.ye[-1]) < 1.0
    assert np.max(np.abs(res.thetae[tail])) <= max(0.5 * np.max(np.abs(res.thetae[head])), 0.05)


@pytest.mark.parametrize("controller", ["smc", "kanayama"])
@pytest.mark.parametrize("speed", [200.0, 500.0])
@pytest.mark.parametrize("theta0", [math.pi / 4, -2.5, math.pi])
def test_closed_loop_hand_made_path(controller, speed, theta0):
    res = simulate(ZIGZAG, EMPTY, (0.0, 0.0, theta0), controller=controller, speed_mm_s=speed, noise_seed=1)
    assert_converges(res)
    assert len(res.t) == len(res.x) == len(res.ye) == len(res.s2)
    assert res.time_s < res.reference_duration_s + 5.0
    assert res.min_clearance_mm == math.inf


def test_closed_loop_from_off_the_path():
    res = simulate(ZIGZAG, EMPTY, (-150.0, 200.0, -1.0), speed_mm_s=300.0)
    assert res.reached and res.final_error_mm < 10.0
    assert abs(res.ye[-1]) < 2.0


def test_noise_is_seeded():
    a = simulate(ZIGZAG, EMPTY, (0.0, 0.0, 0.0), noise_seed=3, noise_std=0.05)
    b = simulate(ZIGZAG, EMPTY, (0.0, 0.0, 0.0), noise_seed=3, noise_std=0.05)
    c = simulate(ZIGZAG, EMPTY, (0.0, 0.0, 0.0))
    assert np.array_equal(a.x, b.x) and not np.array_equal(a.x, c.x)
    assert a.reached


def test_single_point_path_and_timeout():
    res = simulate([], EMPTY, (0.0, 0.0, 0.3))
    assert res.reached and res.time_s == 0.0 and res.final_error_mm == 0.0
    res = simulate([Line((0.0, 0.0), (0.0, 0.0))], EMPTY, (12.0, 0.0, 0.0))
    assert res.reached and res.final_error_mm < 2.0
    res = simulate(ZIGZAG, EMPTY, (0.0, 0.0, 0.0), max_time_s=2.0)
    assert not res.reached and res.time_s <= 2.0 + 1e-9


def test_driven_clearance_and_to_dict():
    wall = Map.from_dict({"obstacles": [{"id": "w", "kind": "polygon",
                                         "points": [[0, 120], [1000, 120], [1000, 200], [0, 200]]}],
                          "bounds": {"xmin": -200, "ymin": -300, "xmax": 1200, "ymax": 300}})
    res = simulate([Line((0.0, 0.0), (900.0, 0.0))], wall, (0.0, 0.0, 0.0))
    assert res.min_clearance_mm == pytest.approx(120.0 - 70.4, abs=0.5)
    doc = res.to_dict({"status": "ok"})
    assert set(doc) == {"path", "reached", "time_s", "final_error_mm", "max_lateral_error_mm",
                        "rms_lateral_error_mm", "min_clearance_mm", "controller"}
    assert doc["path"] == {"status": "ok"} and doc["controller"] == "smc" and doc["reached"] is True
    json.dumps(doc, allow_nan=False)
    # an empty map has infinite clearance; the document stays valid JSON
    json.dumps(simulate(ZIGZAG, EMPTY, (0.0, 0.0, 0.0)).to_dict(None), allow_nan=False)
    tr = res.trace(every=10)
    assert set(tr) >= {"t", "x", "y", "theta", "xr", "yr", "xe", "ye", "thetae"}
    assert tr["t"][-1] == pytest.approx(res.t[-1])


# -- the paper's scenarios (section 5.3: initial pose (20, 0, pi/4), here in mm) -------------------
def paper_cases():
    from nav.scenarios import scenarios

    return [(sc.name, sc.map_doc, tuple(g)) for sc in scenarios().values() for g in sc.goals]


@pytest.fixture(scope="module")
def paper_plans():
    from nav.planning import plan

    plans = {}
    for name, mdoc, goal in paper_cases():
        world = Map.from_dict(mdoc)
        plans[(name, goal)] = (world, plan(world, PAPER_START[:2], goal, "auto"))
    return plans


@pytest.mark.parametrize("name,mdoc,goal", paper_cases(), ids=[f"{c[0]}-{c[2][0]:g},{c[2][1]:g}" for c in paper_cases()])
def test_paper_scenarios(paper_plans, name, mdoc, goal, capsys):
    world, res = paper_plans[(name, goal)]
    assert res.ok, (res.status, res.reason)
    rows = []
    for seed in (None, 1):
        smc = simulate(res, world, PAPER_START, controller="smc", noise_seed=seed)
        kan = simulate(res, world, PAPER_START, controller="kanayama", noise_seed=seed)
        assert_converges(smc)
        assert smc.min_clearance_mm >= 0.0, smc.min_clearance_mm
        assert kan.reached and kan.final_error_mm < 10.0
        rows.append(f"{name} goal {goal} seed {seed}: rms y_e SMC {smc.rms_lateral_error_mm:.2f} mm / "
                    f"Kanayama {kan.rms_lateral_error_mm:.2f} mm; max {smc.max_lateral_error_mm:.2f} / "
                    f"{kan.max_lateral_error_mm:.2f} mm; driven clearance {smc.min_clearance_mm:.1f} / "
                    f"{kan.min_clearance_mm:.1f} mm")
    fast = simulate(res, world, PAPER_START, controller="smc", speed_mm_s=500.0, noise_seed=1)
    assert_converges(fast)
    assert fast.min_clearance_mm >= 0.0
    with capsys.disabled():
        print("\n" + "\n".join(rows))


# -- plots -----------------------------------------------------------------------------------
def test_plots(tmp_path):
    from nav.plot import plot_path, plot_simulation, plot_trace
    from nav.planners.base import DangerCircle, FreeSegment
    from nav.planning import PlanResult
    from nav.segments import sample

    world = Map.from_dict({"obstacles": [{"id": "a", "kind": "circle", "center": [600, 400], "radius": 150},
                                         {"id": "b", "kind": "polygon", "points": [[900, -300], [1100, -300], [1000, -100]]}],
                           "bounds": {"xmin": -300, "ymin": -600, "xmax": 2000, "ymax": 1500}})
    pr = PlanResult("test", "ok", None, (0.0, 0.0), tuple(ZIGZAG[-1].end_point), length_mm=1.0,
                    turning_points=((480.0, 80.0),), danger_circles=(DangerCircle((480.0, 80.0), 80.4),),
                    free_segments=(FreeSegment((700, 400), (950, -150), 300.0, True),
                                   FreeSegment((600, 550), (600, 700), 100.0, False)),
                    segments=tuple(ZIGZAG), polyline=sample(ZIGZAG))
    sim = simulate(pr, world, (0.0, 0.0, 1.0))
    for out in (plot_simulation(world, pr, sim, str(tmp_path / "sim.png"), title="t"),
                plot_path(world, pr, str(tmp_path / "path.png")),
                plot_path(world, pr.to_dict(), str(tmp_path / "path_doc.png")),
                plot_trace(world, sim.trace(every=5), str(tmp_path / "trace.png"), path_polyline=pr.polyline),
                plot_trace(world, {"t": [], "x": [], "y": []}, str(tmp_path / "empty.png"))):
        data = Path(out).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_robot_facing_away_turns_on_the_spot_first():
    """A mission that starts with the robot facing away from the path (the dashboard's second
    mission, reversed) must not swing round at speed: the reference turns on the spot first."""
    from nav.planning import plan
    from nav.scenarios import scenario

    s = scenario("table-1")
    res = plan(s.map, (3000.0, 3000.0), (800.0, 600.0), "auto")
    assert res.ok
    ref = Reference(res.segments, cruise_speed_mm_s=450, start_point=(3000.0, 3000.0), heading=0.75)
    first = ref.sample(0.05)
    assert first.v == 0.0 and abs(first.w) > 0.5  # turning on the spot
    sim = simulate(res, s.map, (3000.0, 3000.0, 0.75), speed_mm_s=450)
    assert sim.reached
    assert sim.max_lateral_error_mm < 20.0
    assert sim.min_clearance_mm >= 0.0
    # a small heading difference (the paper's start) is left to the controller
    ref2 = Reference(res.segments, cruise_speed_mm_s=450, start_point=(3000.0, 3000.0),
                     heading=ref.start_heading + 0.5)
    assert ref2.duration_s < ref.duration_s
