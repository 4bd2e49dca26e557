"""The real robot's backend (hal.khepera4), its transports and the simulator's protocol server.

Against tests/support/fake_agent.py (TCP and pty), sim_robot.protocol_server in-process, and a real
``python -m sim_robot --protocol-port`` process (integration): what needs a real socket, a pty,
a thread and real time. The backend's behaviour itself (units, odometry, pose reset, command
timeout, listener, garbled replies, reconnect backoff) is tested over the in-memory transport on
a manual clock in tests/test_khepera4_memory.py.
"""

from __future__ import annotations

import math
import socket
import threading
import time

import pytest

from hal.base import HalError, RobotDisconnected, WheelCommand
from hal.khepera4 import Khepera4Backend
from hal.protocol import (
    ProtocolError,
    encode_command,
    encode_set_speed,
    parse_reply,
)
from hal.transport import LinkTimeout, SerialTransport, TcpTransport, transport_from_url
from tests.support.fake_agent import FakeAgent
from tests.support.procs import free_port, query_json, start_sim_robot, wait_for, zenoh_session

pytestmark = pytest.mark.timeout(60)


# -- fixtures -------------------------------------------------------------------------------
@pytest.fixture
def make_backend():
    made: list[Khepera4Backend] = []

    def make(target, **kw) -> Khepera4Backend:
        kw.setdefault("timeout_s", 0.2)
        b = Khepera4Backend(target, **kw)
        made.append(b)
        return b

    try:
        yield make
    finally:
        for b in made:
            b.close()


def _tcp(agent: FakeAgent) -> str:
    return f"tcp://127.0.0.1:{agent.port}"


def _drive(backend: Khepera4Backend, vl: float, vr: float, until, timeout: float, period: float = 0.02) -> None:
    """Write (vl, vr) at the control rate until ``until(state)`` or ``timeout``, then stop."""
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            backend.write(WheelCommand(vl, vr))
            s = backend.read()
            if s is not None and until(s):
                break
            time.sleep(period)
    finally:
        backend.write(WheelCommand(0.0, 0.0))


def _wait_stopped(backend: Khepera4Backend, timeout: float = 3.0):
    """Keep writing zeros until two consecutive samples show standing wheels and equal pose."""
    last = None

    def still():
        nonlocal last
        backend.write(WheelCommand(0.0, 0.0))
        s = backend.read()
        ok = (s is not None and last is not None and s.seq > last.seq and s.vl == 0 and s.vr == 0
              and (s.x, s.y, s.theta) == (last.x, last.y, last.theta))
        last = s
        return ok

    assert wait_for(still, timeout, interval=0.05), "the robot did not stop"
    return backend.read()


# -- closing (the threaded path, real time) ------------------------------------------------
@pytest.mark.serial
def test_close_stops_the_wheels(agent, make_backend):
    b = make_backend(_tcp(agent))
    b.connect()
    b.activate()
    b.write(WheelCommand(300.0, 300.0))
    assert wait_for(lambda: agent.units == (442, 442), 1.0)
    t0 = time.monotonic()
    b.close()
    assert time.monotonic() - t0 < 0.5
    assert agent.speed_commands()[-1][1] == (0, 0)
    assert agent.units == (0, 0)
    assert not b.connected
    b.close()  # idempotent


# -- failures: unreachable, dropped, silent, garbled -----------------------------------------
@pytest.mark.serial
def test_connect_refused_raises_promptly(make_backend):
    port = free_port()
    b = make_backend(f"tcp://127.0.0.1:{port}", timeout_s=0.3)
    t0 = time.monotonic()
    with pytest.raises(RobotDisconnected):
        b.connect()
    assert time.monotonic() - t0 < 0.5
    assert not b.connected and b.read() is None
    assert b.info().detail["last_error"]
    with pytest.raises(RobotDisconnected):
        b.write(WheelCommand(0.0, 0.0))


@pytest.mark.serial
def test_connect_to_a_mute_server_raises_within_the_timeout(make_backend):
    with socket.socket() as srv:  # accepts (backlog) but never answers
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        b = make_backend(f"tcp://127.0.0.1:{srv.getsockname()[1]}", timeout_s=0.25)
        t0 = time.monotonic()
        with pytest.raises(RobotDisconnected):
            b.connect()
        assert time.monotonic() - t0 < 0.6


@pytest.mark.serial
def test_dropped_connection_detected_not_hung_and_reconnected(agent, make_backend):
    b = make_backend(_tcp(agent), backoff_initial_s=0.05, backoff_max_s=0.2)
    b.connect()
    b.activate()
    b.write(WheelCommand(200.0, 200.0))
    assert wait_for(lambda: agent.units == (295, 295), 1.0)
    seq_before = b.read().seq
    agent.stop()  # agent gone: connection closed, nobody listening
    t0 = time.monotonic()
    assert wait_for(lambda: not b.connected, 0.5), "loss not detected within 0.5 s"
    assert time.monotonic() - t0 < 0.5
    assert wait_for(lambda: agent.units == (0, 0), 0.2)  # the agent stopped the wheels on the disconnect
    # the caller is never blocked
    t1 = time.monotonic()
    for _ in range(50):
        b.read()
        with pytest.raises(RobotDisconnected):
            b.write(WheelCommand(100.0, 100.0))
        b.info()
    assert time.monotonic() - t1 < 0.25  # 150 calls
    info = b.info()
    assert not info.connected and info.detail["last_error"]
    assert "connection closed" in info.detail["disconnect_reason"]
    assert info.detail["disconnected_for_s"] > 0
    assert info.detail["disconnects"] == 1
    # the agent comes back on the same port: the backend reconnects by itself
    agent.start()
    assert wait_for(lambda: b.connected, 3.0), b.info().detail
    assert b.info().detail["reconnects"] >= 1 and b.info().detail["disconnected_for_s"] is None
    assert agent.units == (0, 0)  # after a reconnect the wheels wait for a new command
    assert wait_for(lambda: b.read().seq > seq_before + 5, 1.0)
    b.write(WheelCommand(200.0, 200.0))
    assert wait_for(lambda: agent.units == (295, 295), 1.0)


@pytest.mark.serial
def test_silent_agent_times_out_and_recovers(agent, make_backend):
    b = make_backend(_tcp(agent), timeout_s=0.15, backoff_initial_s=0.05, backoff_max_s=0.2)
    b.connect()
    assert wait_for(lambda: b.read() is not None, 1.0)
    agent.silent = True
    t0 = time.monotonic()
    assert wait_for(lambda: not b.connected, 0.5)
    assert time.monotonic() - t0 < 0.5
    assert b.info().detail["timeouts"] >= 1
    t1 = time.monotonic()
    b.read()
    assert time.monotonic() - t1 < 0.05
    agent.silent = False
    assert wait_for(lambda: b.connected, 2.0)


# -- serial path ----------------------------------------------------------------------------
def test_serial_over_pty(make_backend):
    with FakeAgent() as a:
        path = a.open_pty()
        b = make_backend(f"serial://{path}?baud=115200")
        assert b.info().detail["transport"] == f"serial:{path}@115200"
        b.connect()
        b.activate()
        _drive(b, 600.0, 600.0, lambda s: s.x >= 300.0, timeout=3.0)
        s = _wait_stopped(b)
        assert s.x == pytest.approx(a.truth()[0], rel=0.01)
        assert a.units == (0, 0)


@pytest.mark.serial
def test_loop_url_echoes_and_is_no_agent(make_backend):
    t = SerialTransport("loop://", timeout_s=0.1)
    with t:
        assert t.request(b"E") == b"E\n"  # loop:// sends the command back
        with pytest.raises(ProtocolError):
            parse_reply(t.request(encode_command("E")), "e")
    b = make_backend("loop://", timeout_s=0.1)
    t0 = time.monotonic()
    with pytest.raises(RobotDisconnected):
        b.connect()
    assert time.monotonic() - t0 < 0.3


@pytest.mark.serial
def test_transport_urls_and_timeouts():
    assert isinstance(transport_from_url("tcp://10.0.0.5:1234"), TcpTransport)
    assert transport_from_url("tcp://robot").describe() == "tcp://robot:50007"
    assert transport_from_url("serial:///dev/ttyUSB0?baud=57600").describe() == "serial:/dev/ttyUSB0@57600"
    assert isinstance(transport_from_url("/dev/ttyACM0"), SerialTransport)
    assert isinstance(transport_from_url("socket://127.0.0.1:5"), SerialTransport)
    for bad in ("", "robot", "tcp://:5", "serial://"):
        with pytest.raises(HalError):
            transport_from_url(bad)
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        t = TcpTransport("127.0.0.1", srv.getsockname()[1], timeout_s=0.1)
        t.open()
        t0 = time.monotonic()
        with pytest.raises(LinkTimeout):
            t.request(b"R")
        assert 0.09 < time.monotonic() - t0 < 0.3
        assert not t.is_open
        with pytest.raises(RobotDisconnected):
            t.request(b"R")


def test_backend_takes_a_transport_object(agent, make_backend):
    b = make_backend(TcpTransport("127.0.0.1", agent.port, timeout_s=0.2))
    b.connect()
    assert wait_for(lambda: b.read() is not None, 1.0)
    with pytest.raises(HalError):
        Khepera4Backend(object())  # type: ignore[arg-type]
    with pytest.raises(HalError):
        Khepera4Backend("tcp://127.0.0.1:1", odom_hz=0)


def test_tcp_transport_rejects_an_oversized_reply():
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        t = TcpTransport("127.0.0.1", srv.getsockname()[1], timeout_s=0.5)
        t.open()
        conn, _ = srv.accept()
        with conn:
            conn.sendall(b"r,1,2\r\n")  # stale: must be drained, not taken for the reply
            time.sleep(0.05)

            def answer():
                conn.recv(100)
                conn.sendall(b"r," + b"9" * 300 + b"\r\nr,3,4\r\n")

            th = threading.Thread(target=answer)
            th.start()
            with pytest.raises(ProtocolError):
                t.request(b"R")
            th.join()
            threading.Thread(target=lambda: (conn.recv(100), conn.sendall(b"r,5,6\r\n"))).start()
            assert parse_reply(t.request(b"R"), "r") == (5, 6)
        t.close()


# -- the simulator's protocol server, in-process ---------------------------------------------
class _Line:
    """A raw protocol client."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=1.0)
        self.buf = b""

    def ask(self, line: bytes) -> bytes:
        self.sock.sendall(line)
        while b"\n" not in self.buf:
            data = self.sock.recv(4096)
            if not data:
                raise ConnectionError("closed")
            self.buf += data
        reply, _, self.buf = self.buf.partition(b"\n")
        return reply + b"\n"

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def sim_server():
    from sim_robot.protocol_server import serve_in_thread
    from sim_robot.sim import Simulator

    sim = Simulator(deadman_s=None, max_accel_mm_s2=math.inf)  # only the server's deadman
    server = serve_in_thread(sim, "127.0.0.1", 0)
    try:
        yield sim, server
    finally:
        server.close()


def test_protocol_server_commands(sim_server):
    sim, server = sim_server
    assert server.port > 0
    c = _Line(server.port)
    try:
        assert parse_reply(c.ask(b"B\n"), "b") == (0x42,)
        assert c.ask(b"B\n") == b"b,E,2\r\n"
        assert c.ask(encode_set_speed(295, -100)) == b"d\r\n"
        assert sim.command() == pytest.approx((295 * 0.6781, -100 * 0.6781))
        sim.step(0.1)
        assert parse_reply(c.ask(b"E\r\n"), "e") == (295, -100)
        left, right = parse_reply(c.ask(b"R\n"), "r")
        assert left == pytest.approx(295 * 10, abs=2) and right == pytest.approx(-100 * 10, abs=2)
        assert c.ask(b"Q,100,-7\n") == b"q\r\n"
        assert parse_reply(c.ask(b"R\r"), "r") == (100, -7)  # a lone \r ends a line too
        assert c.ask(b"I\n") == b"i\r\n"
        assert parse_reply(c.ask(b"R\n"), "r") == (0, 0)
        assert len(parse_reply(c.ask(b"N\n"), "n")) == 12
        assert len(parse_reply(c.ask(b"G\n"), "g")) == 5
        assert parse_reply(c.ask(b"V,0\n"), "v") == (7400,)
        assert c.ask(b"V,4\n") == b"v,31.5\r\n"
        assert c.ask(b"D,5000,-5000\n") == b"d\r\n"  # clamped (server 1500, sim 1474 units)
        assert sim.command()[0] == pytest.approx(1474 * 0.6781)
        assert c.ask(b"X\n") == b"$\r\n"  # stock errors until the hello
        assert c.ask(b"D,1\n") == b"$\r\n"
        assert c.ask(b"Y\n") == b"y,2,250,1\r\n"  # revision 2, 250 ms deadman, this connection owns
        assert c.ask(b"X\n") == b"$,unsupported\r\n"
        assert c.ask(b"x\n") == b"$,unknown_command\r\n"
        assert c.ask(b"D,1\n") == b"$,bad_args\r\n"
        assert c.ask(b"V,9\n") == b"$,bad_args\r\n"
        assert c.ask(b"D," + b"1" * 300 + b"\n") == b"$,line_too_long\r\n"
        assert c.ask(b"\xff\x00garbage\n").startswith(b"$,")
        assert c.ask(b"D,0,0\n") == b"d\r\n"  # still serving
    finally:
        c.close()


@pytest.mark.serial
def test_protocol_server_deadman_stops_within_300ms(sim_server):
    sim, server = sim_server
    c = _Line(server.port)
    try:
        c.ask(b"D,442,442\n")
        t_last = time.monotonic()
        assert sim.command() != (0.0, 0.0)
        assert wait_for(lambda: sim.command() == (0.0, 0.0), 1.0, interval=0.002)
        elapsed = time.monotonic() - t_last
        assert 0.24 <= elapsed <= 0.3, elapsed
        assert server.deadman_trips == 1
        # keep-alives (E) hold the command: no trip while the controller talks
        c.ask(b"D,442,442\n")
        for _ in range(30):
            c.ask(b"E\n")
            time.sleep(0.02)
        assert sim.command() != (0.0, 0.0)
        assert server.deadman_trips == 1
    finally:
        c.close()


def test_protocol_server_stops_on_disconnect_and_refuses_a_second_controller(sim_server):
    # issue 9 replaced "a new connection closes the first" by one owner at a time (the
    # connection is the identity): the second connection is served reads but its D is refused
    sim, server = sim_server
    c1 = _Line(server.port)
    c1.ask(b"D,300,300\n")
    c1.close()
    assert wait_for(lambda: sim.command() == (0.0, 0.0), 0.1, interval=0.002)
    c1 = _Line(server.port)
    c1.ask(b"D,300,300\n")
    c2 = _Line(server.port)
    try:
        assert len(parse_reply(c2.ask(b"R\n"), "r")) == 2
        assert c2.ask(b"D,100,100\n") == b"$\r\n"  # refused (stock error before the hello)
        assert c2.ask(b"Y\n") == b"y,2,250,-1\r\n"  # another connection owns the wheels
        assert c2.ask(b"D,100,100\n") == b"$,not_owner\r\n"
        assert c2.ask(b"I\n") == b"$,not_owner\r\n"
        assert sim.command()[0] == pytest.approx(300 * 0.6781)
        assert c1.ask(b"D,300,300\n") == b"d\r\n"  # c1 still drives
        assert c2.ask(b"C\n") == b"c\r\n"  # an explicit claim: wheels zeroed, c2 owns them
        assert sim.command() == (0.0, 0.0)
        assert c1.ask(b"D,300,300\n") == b"$\r\n"
        assert c2.ask(b"D,300,300\n") == b"d\r\n"
        assert sim.command()[0] > 0
    finally:
        c1.close()
        c2.close()


def test_backend_against_protocol_server_in_process():
    from sim_robot.protocol_server import serve_in_thread
    from sim_robot.sim import Simulator

    sim = Simulator()
    stop = threading.Event()

    def physics():
        t = time.monotonic()
        sim.step(0.0, now=t)
        while not stop.wait(0.005):
            now = time.monotonic()
            sim.step(now - t, now=now)
            t = now

    th = threading.Thread(target=physics, daemon=True)
    th.start()
    server = serve_in_thread(sim)
    b = Khepera4Backend(f"tcp://127.0.0.1:{server.port}")
    try:
        b.connect()
        b.activate()
        _drive(b, 400.0, 400.0, lambda s: s.x >= 300.0, timeout=3.0)
        s = _wait_stopped(b)
        tx, ty, _ = sim.truth()
        assert s.x == pytest.approx(tx, rel=0.01) and abs(s.y - ty) < 1.0
    finally:
        b.close()
        server.close()
        stop.set()
        th.join(1.0)


# -- the real sim_robot process ---------------------------------------------------------------
@pytest.fixture
def sim_process():
    zport, pport = free_port(), free_port()
    prefix = f"kh4t{zport}"
    with start_sim_robot(zport, ["--protocol-port", str(pport), "--prefix", prefix]) as proc:
        assert f"protocol tcp 127.0.0.1:{pport}" in proc.ready_match.string
        with zenoh_session(zport) as session:
            yield proc, session, prefix, pport


@pytest.mark.integration
def test_drive_one_metre_against_sim_robot_process(sim_process, make_backend):
    proc, session, prefix, pport = sim_process
    start = query_json(session, f"{prefix}/sim/pose")
    b = make_backend(f"tcp://127.0.0.1:{pport}")
    b.connect()
    b.activate()
    _drive(b, 600.0, 600.0, lambda s: s.x >= 1000.0, timeout=5.0)
    s = _wait_stopped(b, timeout=4.0)
    truth = query_json(session, f"{prefix}/sim/pose")
    driven = math.hypot(truth["x"] - start["x"], truth["y"] - start["y"])
    assert driven > 1000.0
    assert math.hypot(s.x, s.y) == pytest.approx(driven, rel=0.01)
    assert abs(s.theta - (truth["theta"] - start["theta"])) < 0.01
    b.close()
    assert proc.poll() is None


@pytest.mark.serial
@pytest.mark.integration
def test_deadman_and_disconnect_against_sim_robot_process(sim_process):
    proc, session, prefix, pport = sim_process
    c = _Line(pport)
    try:
        assert c.ask(b"D,442,442\n") == b"d\r\n"  # 300 mm/s, then silence
        time.sleep(0.6)
        p1 = query_json(session, f"{prefix}/sim/pose")
        time.sleep(0.2)
        p2 = query_json(session, f"{prefix}/sim/pose")
        assert 0.0 < p1["x"] < 0.3 * 300.0  # moved, then stopped by the deadman
        assert p2["x"] == pytest.approx(p1["x"], abs=1e-6)
        assert c.ask(b"E\n") == b"e,0,0\r\n"
        assert c.ask(b"D,442,442\n") == b"d\r\n"
        time.sleep(0.1)
    finally:
        c.close()
    time.sleep(0.3)
    p3 = query_json(session, f"{prefix}/sim/pose")
    time.sleep(0.15)
    p4 = query_json(session, f"{prefix}/sim/pose")
    assert p4["x"] == pytest.approx(p3["x"], abs=1e-6)  # stopped on disconnect


def test_protocol_server_rev1_dialect():
    """``sim_robot --protocol rev1`` over TCP: revision 1's replies and errors with LF endings,
    a line ends with LF only (a lone CR is part of the line), one owner (``z,not_owner``), the
    owner's hang-up stops the wheels and frees them."""
    from sim_robot.protocol_server import serve_in_thread
    from sim_robot.sim import Simulator

    sim = Simulator(deadman_s=None, max_accel_mm_s2=math.inf)
    server = serve_in_thread(sim, "127.0.0.1", 0, dialect="rev1")
    c1, c2 = _Line(server.port), _Line(server.port)
    try:
        assert c1.ask(b"B\n") == b"b,1,66\n" and c1.ask(b"Y\n") == b"z,unknown_command\n"
        assert c1.ask(b"E\rE\n") == b"z,bad_args\n" and c1.ask(b"E\r\n") == b"e,0,0\n"
        assert c1.ask(b"G,0,0\n") == b"g\n" and c1.ask(b"D,300,300\n") == b"d\n"
        assert c2.ask(b"D,100,100\n") == b"z,not_owner\n" and server.refused == 1
        assert sim.command()[0] == pytest.approx(300 * 0.6781)
        assert len(parse_reply(c1.ask(b"H\n"), "h", "rev1")) == 2 and len(parse_reply(c1.ask(b"N\n"), "n", "rev1")) == 8
        c1.close()
        assert wait_for(lambda: sim.command() == (0.0, 0.0), 1.0)  # the owner hung up: stopped
        assert c2.ask(b"D,100,100\n") == b"d\n"  # and the wheels are free
    finally:
        c1.close()
        c2.close()
        server.close()


def test_protocol_server_kh4server_dialect_is_the_stock_server():
    """``sim_robot --protocol kh4server``: stock letters only, every error a bare ``$``, no
    ownership (any connection drives) and no deadman (silence and hang-ups leave the wheels
    turning), as K-Team's kh4server."""
    from sim_robot.protocol_server import serve_in_thread
    from sim_robot.sim import Simulator

    sim = Simulator(deadman_s=None, max_accel_mm_s2=math.inf)
    server = serve_in_thread(sim, "127.0.0.1", 0, dialect="kh4server")
    c1, c2 = _Line(server.port), _Line(server.port)
    try:
        assert c1.ask(b"B\n") == b"b,E,2\r\n"
        for line in (b"Y\n", b"C\n", b"Q,0,0\n", b"W,1\n", b"X\n", b"D,1\n", b"\n"):
            assert c1.ask(line) == b"$\r\n", line
        assert c1.ask(b"D,300,300\n") == b"d\r\n"
        assert c2.ask(b"D,100,100\n") == b"d\r\n"  # no owner: the last one wins
        assert sim.command()[0] == pytest.approx(100 * 0.6781)
        time.sleep(0.4)  # silence past 250 ms: nothing stops
        assert sim.command()[0] == pytest.approx(100 * 0.6781) and server.deadman_trips == 0
        c2.close()
        time.sleep(0.1)  # nor does the driver's hang-up
        assert sim.command()[0] == pytest.approx(100 * 0.6781)
        assert c1.ask(b"I\n") == b"i\r\n" and len(parse_reply(c1.ask(b"R\n"), "r")) == 2
    finally:
        c1.close()
        server.close()
