"""The simulator: unit tests of the physics, integration tests of the sim_robot process."""

from __future__ import annotations

import importlib.util
import json
import math
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nav.robot import PULSE_TO_MM, SPEED_UNIT_MM_S
from sim_robot.sim import Simulator
from tests.support.procs import (
    JsonCollector,
    ROOT,
    free_port,
    managed_process,
    python_env,
    query_json,
    sim_robot_cmd,
    start_sim_robot,
    zenoh_session,
)

# ---------------------------------------------------------------------------------------------
# Simulator (pure physics)
# ---------------------------------------------------------------------------------------------


def run(sim: Simulator, seconds: float, vl: float | None = None, vr: float | None = None,
        cmd_hz: float = 20.0) -> None:
    """Advance ``seconds`` of sim time, re-sending (vl, vr) at cmd_hz when given."""
    steps = round(seconds * cmd_hz)
    for _ in range(steps):
        if vl is not None:
            sim.set_command(vl, vr)
        sim.step(1.0 / cmd_hz)


def is_unit_multiple(v: float) -> bool:
    k = v / SPEED_UNIT_MM_S
    return abs(k - round(k)) < 1e-9


def test_commands_are_quantised_to_firmware_units():
    sim = Simulator()
    vl, vr = sim.set_command(100.0, -52.7)
    assert is_unit_multiple(vl) and is_unit_multiple(vr)
    assert vl == pytest.approx(147 * SPEED_UNIT_MM_S)
    assert vr == pytest.approx(-78 * SPEED_UNIT_MM_S)
    run(sim, 0.5, 100.0, -52.7)
    assert sim.wheel_speeds() == pytest.approx((vl, vr))
    assert sim.wheel_speed_units() == (147, -78)


def test_speed_is_clamped_per_wheel():
    sim = Simulator(max_wheel_speed_mm_s=500.0)
    vl, vr = sim.set_command(5000.0, -100.0)
    assert vl == pytest.approx(math.floor(500.0 / SPEED_UNIT_MM_S) * SPEED_UNIT_MM_S)
    assert vl <= 500.0
    assert vr == pytest.approx(-147 * SPEED_UNIT_MM_S)
    assert sim.set_speed_units(10_000, -10_000) == (737, -737)


@settings(max_examples=60, deadline=None)
@given(st.floats(-3000, 3000), st.floats(-3000, 3000))
def test_commanded_speeds_are_units_within_limit(vl, vr):
    sim = Simulator()
    for want, got in zip((vl, vr), sim.set_command(vl, vr)):
        assert is_unit_multiple(got)
        assert abs(got) <= 1000.0
        clamped = max(-1000.0, min(1000.0, want))
        # nearest unit, or one unit inside the limit when rounding would exceed it
        tol = SPEED_UNIT_MM_S / 2 if abs(want) < 999.0 else SPEED_UNIT_MM_S
        assert abs(got - clamped) <= tol + 1e-9


def test_acceleration_is_limited_per_wheel():
    sim = Simulator(max_accel_mm_s2=1000.0)
    sim.set_command(500.0, -200.0)
    sim.step(0.1)
    vl, vr = sim.wheel_speeds()
    assert vl == pytest.approx(100.0, abs=SPEED_UNIT_MM_S)
    assert vr == pytest.approx(-100.0, abs=SPEED_UNIT_MM_S)
    sim.set_command(500.0, -200.0)
    sim.step(0.2)
    vl, vr = sim.wheel_speeds()
    assert vl == pytest.approx(300.0, abs=SPEED_UNIT_MM_S)
    assert vr == pytest.approx(-200.0, abs=SPEED_UNIT_MM_S)  # reached, no overshoot


def test_deadman_stops_without_commands():
    sim = Simulator(deadman_s=0.25, max_accel_mm_s2=math.inf)
    sim.set_command(200.0, 200.0)
    sim.step(0.2)
    assert sim.wheel_speeds()[0] > 190.0 and not sim.deadman_tripped
    sim.step(0.055)
    assert sim.wheel_speeds() == (0.0, 0.0)
    assert sim.command() == (0.0, 0.0)
    assert sim.deadman_tripped
    x = sim.truth()[0]
    sim.step(1.0)
    assert sim.truth()[0] == x
    sim.set_command(100.0, 100.0)
    sim.step(0.1)
    assert not sim.deadman_tripped and sim.wheel_speeds()[0] > 90.0


def test_deadman_uses_callers_clock_and_regular_commands_keep_it_quiet():
    sim = Simulator(deadman_s=0.25)
    t = 1000.0
    for _ in range(40):  # 2 s of commands at 20 Hz on the caller's clock
        sim.set_command(100.0, 100.0, now=t)
        t += 0.05
        sim.step(0.05, now=t)
    assert not sim.deadman_tripped and sim.wheel_speeds()[0] > 99.0
    sim.step(0.3, now=t + 0.3)
    assert sim.deadman_tripped and sim.wheel_speeds() == (0.0, 0.0)


def test_deadman_can_be_disabled():
    sim = Simulator(deadman_s=None)
    sim.set_command(100.0, 100.0)
    sim.step(5.0)
    assert sim.wheel_speeds()[0] > 99.0


def test_straight_line_and_turn_in_sim_time():
    sim = Simulator(pose=(0.0, 0.0, math.pi / 4), max_accel_mm_s2=math.inf, deadman_s=None)
    sim.set_command(200.0, 200.0)
    sim.step(2.0)
    x, y, th = sim.truth()
    assert math.hypot(x, y) == pytest.approx(400.0, rel=1e-3)
    assert math.atan2(y, x) == pytest.approx(math.pi / 4, abs=1e-6)
    sim = Simulator(max_accel_mm_s2=math.inf, deadman_s=None)
    sim.set_command(-52.7, 52.7)
    sim.step(1.0)
    assert sim.truth()[2] == pytest.approx(1.0, rel=0.01)
    assert sim.odometry()["w"] == pytest.approx(1.0, rel=0.01)


def test_step_is_split_into_physics_substeps():
    a = Simulator(physics_hz=200.0, deadman_s=None)
    b = Simulator(physics_hz=200.0, deadman_s=None)
    for s in (a, b):
        s.set_command(300.0, 150.0)
    a.step(1.0)
    for _ in range(200):
        b.step(0.005)
    assert a.truth() == pytest.approx(b.truth(), abs=1e-6)
    assert a.stats["steps"] == 200 and a.time == pytest.approx(1.0)


def test_encoders_count_integer_pulses_and_reset():
    sim = Simulator(deadman_s=None, max_accel_mm_s2=math.inf)
    sim.set_command(100.0, -50.0)
    sim.step(1.0)
    left, right = sim.encoders()
    assert isinstance(left, int) and isinstance(right, int)
    vl, vr = sim.command()
    assert left == pytest.approx(vl / PULSE_TO_MM, abs=2)
    assert right == pytest.approx(vr / PULSE_TO_MM, abs=2)
    pose_before = sim.odometry()
    sim.reset_encoders()
    assert sim.encoders() == (0, 0)
    assert sim.odometry() == pose_before  # odometry does not jump
    sim.step(0.5)
    left2, _ = sim.encoders()
    assert left2 == pytest.approx(0.5 * vl / PULSE_TO_MM, abs=2)
    sim.set_encoders(1000, -1000)
    assert sim.encoders() == (1000, -1000)


def test_without_slip_odometry_matches_truth():
    sim = Simulator(deadman_s=None)
    for vl, vr in ((200.0, 200.0), (150.0, 50.0), (-80.0, 80.0), (300.0, 280.0)):
        sim.set_command(vl, vr)
        sim.step(1.0)
    tx, ty, tth = sim.truth()
    o = sim.odometry()
    assert math.hypot(o["x"] - tx, o["y"] - ty) < 0.5
    assert abs(o["theta"] - tth) < 1e-3


def test_slip_makes_odometry_drift_from_truth_reproducibly():
    def drive(seed):
        sim = Simulator(deadman_s=None, slip_std=0.05, noise_seed=seed)
        sim.set_command(200.0, 200.0)
        sim.step(3.0)
        return sim.truth(), sim.odometry()

    (tx, ty, _), odo = drive(7)
    # the wheels turned the full distance (odometry), the robot moved less (truth)
    # 3 s at 200.04 mm/s minus the 0.2 s ramp at 1000 mm/s^2 (20 mm)
    assert odo["x"] == pytest.approx(200.04 * 3.0 - 20.0, abs=1.0)
    dist_truth = math.hypot(tx, ty)
    assert dist_truth < odo["x"] - 10.0
    assert drive(7) == drive(7)
    assert drive(7)[0] != drive(8)[0]


def test_set_pose_sets_truth_and_odometry():
    sim = Simulator(pose=(1.0, 2.0, 0.5))
    assert sim.truth() == (1.0, 2.0, 0.5)
    sim.set_pose(100.0, -50.0, 4.0)
    x, y, th = sim.truth()
    assert (x, y) == (100.0, -50.0) and th == pytest.approx(4.0 - 2 * math.pi)
    o = sim.odometry()
    assert (o["x"], o["y"], o["theta"]) == (x, y, th)
    assert sim.pose == sim.truth()


@pytest.mark.parametrize("bad", [math.nan, math.inf, "fast", None, True])
def test_bad_command_is_refused(bad):
    sim = Simulator()
    with pytest.raises(ValueError):
        sim.set_command(bad, 0.0)
    assert sim.command() == (0.0, 0.0)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError):
        Simulator(physics_hz=0)
    with pytest.raises(ValueError):
        Simulator(slip_std=-1)
    with pytest.raises(ValueError):
        Simulator(obstacles=[{"kind": "circle", "center": [0, 0], "radius": -1}])


def test_proximity_zero_without_map_and_sees_obstacles():
    sim = Simulator()
    assert sim.proximity() == [0] * 8
    doc = {"obstacles": [
        {"id": "c", "kind": "circle", "center": [150.0, 0.0], "radius": 40.0},  # 39.6 mm ahead
        {"id": "w", "kind": "polygon", "points": [[-100, -200], [100, -200], [100, -120], [-100, -120]]},
    ]}
    assert sim.set_obstacles(doc) == 2
    ir = sim.proximity()
    assert ir[3] > 300  # front
    assert ir[5] > 0  # right sees the wall 49.6 mm away
    assert ir[1] == 0 and ir[7] == 0 and ir[0] == 0  # left, back, back-left
    assert ir[3] > ir[5]  # closer is bigger
    sim.set_pose(0.0, 0.0, math.pi)  # turn around: the obstacle is behind
    assert sim.proximity()[7] == ir[3]
    assert sim.proximity()[3] == 0


def test_simulator_is_thread_safe():
    sim = Simulator(deadman_s=None)
    errors = []

    def commander():
        try:
            for i in range(2000):
                sim.set_command(i % 300, -(i % 200))
                sim.odometry()
                sim.encoders()
        except Exception as exc:  # pragma: no cover
            errors.append(exc)

    threads = [threading.Thread(target=commander) for _ in range(3)]
    for t in threads:
        t.start()
    for _ in range(2000):
        sim.step(0.005)
    for t in threads:
        t.join()
    assert not errors


# ---------------------------------------------------------------------------------------------
# The sim_robot process over Zenoh
# ---------------------------------------------------------------------------------------------


def _unwrap(thetas):
    out = [thetas[0]]
    for a in thetas[1:]:
        d = (a - out[-1] + math.pi) % (2 * math.pi) - math.pi
        out.append(out[-1] + d)
    return out


class Link:
    """A test client of one sim_robot process."""

    def __init__(self, proc, session, port):
        self.proc, self.session, self.port = proc, session, port
        self.cmd_pub = session.declare_publisher("khepera/cmd/wheels")
        self.odom = JsonCollector(session, "khepera/odom")
        self.truth = JsonCollector(session, "khepera/sim/truth")
        self.seq = 0

    def send(self, vl, vr):
        self.seq += 1
        self.cmd_pub.put(json.dumps({"stamp": time.time(), "seq": self.seq, "vl": vl, "vr": vr}))

    def drive(self, vl, vr, seconds, hz=20.0):
        """Send (vl, vr) at hz for ``seconds``; returns (time.time(), monotonic) of the last."""
        t0 = time.monotonic()
        k = 0
        while True:
            self.send(vl, vr)
            last = (time.time(), time.monotonic())
            k += 1
            nxt = t0 + k / hz
            if nxt > t0 + seconds + 1e-9:
                break
            time.sleep(max(0.0, nxt - time.monotonic()))
        return last

    def set_pose(self, x, y, theta):
        return query_json(self.session, "khepera/sim/pose", json.dumps({"x": x, "y": y, "theta": theta}))

    def wait_stopped(self, timeout=2.0):
        since = time.monotonic()
        assert self.odom.wait_until(lambda d: d["vl"] == 0 and d["vr"] == 0, timeout, since), "robot did not stop"

    def reset(self, pose=(0.0, 0.0, 0.0)):
        self.send(0.0, 0.0)
        self.wait_stopped()
        self.set_pose(*pose)
        since = time.monotonic()
        assert self.odom.wait_until(lambda d: abs(d["x"] - pose[0]) < 1e-6 and abs(d["y"] - pose[1]) < 1e-6, 2.0, since)


@pytest.fixture(scope="module")
def link():
    port = free_port()
    with start_sim_robot(port, ["--rate", "100"]) as proc, zenoh_session(port) as session:
        lk = Link(proc, session, port)
        assert lk.odom.wait_count(3, 5.0), "no odometry from sim_robot"
        yield lk
        lk.odom.close()
        lk.truth.close()


@pytest.mark.integration
def test_straight_line_400_mm_along_heading(link):
    heading = 0.6
    link.reset((100.0, -50.0, heading))
    link.drive(200.0, 200.0, 2.0)
    link.send(0.0, 0.0)
    link.wait_stopped()
    time.sleep(0.05)
    for coll in (link.truth, link.odom):
        d = coll.latest()
        dx, dy = d["x"] - 100.0, d["y"] + 50.0
        along = dx * math.cos(heading) + dy * math.sin(heading)
        across = -dx * math.sin(heading) + dy * math.cos(heading)
        assert along == pytest.approx(400.0, rel=0.05)
        assert abs(across) < 2.0
        assert d["theta"] == pytest.approx(heading, abs=1e-3)


@pytest.mark.integration
def test_opposite_wheels_turn_at_one_rad_per_s(link):
    link.reset()
    since = time.monotonic()
    link.drive(-52.7, 52.7, 1.5)
    docs = link.odom.docs(since)
    link.send(0.0, 0.0)
    moving = [d for d in docs if d["vr"] > 52.0]
    plateau = moving[5:]  # past the acceleration ramp (53 ms at 1000 mm/s^2)
    assert len(plateau) >= 50
    th = _unwrap([d["theta"] for d in plateau])
    rate = (th[-1] - th[0]) / (plateau[-1]["stamp"] - plateau[0]["stamp"])
    assert rate == pytest.approx(1.0, rel=0.03)
    assert plateau[-1]["w"] == pytest.approx(1.0, rel=0.01)
    assert abs(plateau[-1]["v"]) < 1e-6
    x, y = plateau[-1]["x"], plateau[-1]["y"]
    assert math.hypot(x, y) < 1.0  # turning in place
    link.wait_stopped()


@pytest.mark.serial
@pytest.mark.integration
def test_deadman_stops_within_300_ms_of_last_command(link):
    link.reset()
    last_wall, last_mono = link.drive(200.0, 200.0, 0.5)
    stopped = link.odom.wait_until(lambda d: d["stamp"] > last_wall and d["vl"] == 0.0 and d["vr"] == 0.0,
                                   2.0, last_mono)
    assert stopped is not None, "the deadman did not stop the wheels"
    still_moving = [d for d in link.odom.docs(last_mono) if d["stamp"] < last_wall + 0.2]
    assert still_moving and all(d["vl"] > 150.0 for d in still_moving)  # it was the deadman
    assert stopped["stamp"] - last_wall <= 0.300


@pytest.mark.integration
def test_pose_queryable_gets_and_sets(link):
    link.reset()
    reply = link.set_pose(1234.5, -321.0, 2.5)
    assert reply["x"] == 1234.5 and reply["y"] == -321.0 and reply["theta"] == pytest.approx(2.5)
    got = query_json(link.session, "khepera/sim/pose")
    assert (got["x"], got["y"], got["theta"]) == (reply["x"], reply["y"], reply["theta"])
    since = time.monotonic()
    assert link.odom.wait_until(lambda d: d["x"] == 1234.5 and d["y"] == -321.0, 2.0, since)
    assert link.truth.wait_until(lambda d: d["x"] == 1234.5, 2.0, since)
    with pytest.raises(RuntimeError, match="bad pose"):
        query_json(link.session, "khepera/sim/pose", '{"x": "here"}')
    with pytest.raises(RuntimeError, match="bad pose"):
        query_json(link.session, "khepera/sim/pose", "not json")
    assert query_json(link.session, "khepera/sim/pose")["x"] == 1234.5
    link.reset()


@pytest.mark.integration
def test_malformed_commands_are_ignored(link):
    link.reset()
    for junk in (b"\xff\xfe garbage", b"", b"[]", b"{}", b'{"vl": "a", "vr": 1}', b'{"vl": NaN, "vr": 0}',
                 b'{"vl": Infinity, "vr": 0}', b'{"vl": true, "vr": 1}', b'{"vr": 5}', b"null"):
        link.cmd_pub.put(junk)
    time.sleep(0.2)
    assert link.proc.poll() is None
    since = time.monotonic()
    link.send(100.0, 100.0)
    assert link.odom.wait_until(lambda d: d["vl"] > 50.0, 1.0, since), "valid command ignored after junk"
    assert any("malformed" in line for line in link.proc.stderr_lines)
    link.reset()


@pytest.mark.serial
@pytest.mark.integration
@pytest.mark.parametrize("rate", [50, 200])
def test_odometry_rate_and_increasing_seq(rate):
    port = free_port()
    with start_sim_robot(port, ["--rate", str(rate), "--pose", "100,200,1.5"]) as _proc, \
            zenoh_session(port) as session, JsonCollector(session, "khepera/odom") as odom:
        assert odom.wait_count(2, 5.0)
        first = odom.docs()[0]
        assert (first["x"], first["y"], first["theta"]) == (100.0, 200.0, 1.5)
        t0 = time.monotonic()
        time.sleep(1.0)
        docs = odom.docs(t0)
        assert 0.9 * rate <= len(docs) <= 1.1 * rate
        seqs = [d["seq"] for d in odom.docs()]
        assert all(b > a for a, b in zip(seqs, seqs[1:]))
        period = (docs[-1]["stamp"] - docs[0]["stamp"]) / (len(docs) - 1)
        assert period == pytest.approx(1.0 / rate, rel=0.02)
        assert set(docs[0]) >= {"stamp", "seq", "x", "y", "theta", "v", "w", "vl", "vr"}


@pytest.mark.integration
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_ends_process_cleanly_within_2_s(sig):
    port = free_port()
    with start_sim_robot(port) as proc, zenoh_session(port) as session:
        with JsonCollector(session, "khepera/odom") as odom:
            assert odom.wait_count(2, 5.0)
        t0 = time.monotonic()
        proc.send_signal(sig)
        rc = proc.wait(2.0)
        assert time.monotonic() - t0 < 2.0
        assert rc == 0, proc.stderr_lines


@pytest.mark.integration
def test_port_in_use_exits_with_message():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        res = subprocess.run(sim_robot_cmd(port), capture_output=True, text=True, timeout=15,
                             env=python_env(), cwd=ROOT)
    assert res.returncode == 1
    assert "cannot start zenoh" in res.stderr


@pytest.mark.parametrize("args", [["--pose", "1,2,x"], ["--rate", "0"], ["--rate", "fast"],
                                  ["--physics-hz", "-5"], ["--listen", "nowhere"], ["--prefix", "a/*"],
                                  ["--zenoh-config", "/nonexistent.json5"], ["--bogus"]])
def test_bad_flags_exit_2_with_one_line(args):
    res = subprocess.run([sys.executable, "-m", "sim_robot", *args], capture_output=True, text=True,
                         timeout=15, env=python_env(), cwd=ROOT)
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert res.stdout == ""


@pytest.mark.integration
def test_protocol_port_flag():
    port, pport = free_port(), free_port()
    args = ["--protocol-port", str(pport)]
    if importlib.util.find_spec("sim_robot.protocol_server") is None:
        res = subprocess.run(sim_robot_cmd(port, args), capture_output=True, text=True, timeout=15,
                             env=python_env(), cwd=ROOT)
        assert res.returncode == 2 and "protocol_server" in res.stderr
        return
    with managed_process(sim_robot_cmd(port, args), r"^sim_robot ready:.*protocol") as proc:
        assert "protocol" in proc.ready_match.string
        with socket.create_connection(("127.0.0.1", pport), timeout=2.0):
            pass


def test_main_module_is_importable_without_protocol_server():
    # the guard: merely importing and parsing must not need sim_robot.protocol_server
    from sim_robot.__main__ import build_parser

    ns = build_parser().parse_args(["--pose", "1,2,3", "--rate", "25"])
    assert ns.pose == (1.0, 2.0, 3.0) and ns.rate == 25.0 and ns.protocol_port == 0
