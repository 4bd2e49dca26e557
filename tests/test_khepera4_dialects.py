"""The khepera4 backend's dialects (our agent's revision 2 and revision 1, K-Team's stock
server) and its streaming mode, against the one robot-side implementation of the protocol
(sim_robot.protocol_server's Session, through tests/support/fake_agent.py): in memory on a
manual clock, and over real TCP. A revision-1 agent is recognised by its ``z,...`` answer to the
hello and polled; a robot answering ``$`` (the stock server) is refused with a message naming
the stock dialect."""

from __future__ import annotations

import logging
import math
import time

import pytest

from hal.base import HalError, RobotDisconnected, WheelCommand
from hal.khepera4 import Khepera4Backend, load_calibration, parse_robot_url
from nav.clock import ManualClock
from tests.support.fake_agent import FakeAgent
from tests.support.procs import wait_for
from tests.test_khepera4_memory import Rig

pytestmark = pytest.mark.timeout(60)


def test_robot_urls():
    u = parse_robot_url("tcp://10.0.0.5:50007")
    assert (u.dialect, u.network, u.stream, u.revision, u.transport_url) == (
        "agent", True, True, None, "tcp://10.0.0.5:50007")  # streaming by default, revision detected
    assert parse_robot_url("tcp://r:1?stream=0").stream is False
    assert parse_robot_url("tcp://r:1?stream=0").transport_url == "tcp://r:1"
    u = parse_robot_url("tcp://r:1?rev=1")
    assert (u.revision, u.stream, u.transport_url) == (1, False, "tcp://r:1")  # revision 1 is polled
    u = parse_robot_url("tcp://r:1?rev=2&stream=0")
    assert (u.revision, u.stream) == (2, False)
    u = parse_robot_url("serial:///dev/ttyUSB0?baud=115200&rev=1")
    assert (u.dialect, u.network, u.revision) == ("agent", False, 1) and u.transport_url.endswith("?baud=115200")
    u = parse_robot_url("kh4server+tcp://10.0.0.5:4000")
    assert (u.dialect, u.network, u.stream, u.transport_url) == ("kh4server", True, False, "tcp://10.0.0.5:4000")
    u = parse_robot_url("kh4server+serial:///dev/ttyUSB0")
    assert (u.dialect, u.network) == ("kh4server", False)
    for bad, why in (("", "bad robot URL"), ("tcp://r:1?stream=maybe", "not 0 or 1"), ("tcp://r:1?bogus=1", "bogus"),
                     ("kh4server+tcp://r:1?stream=1", "stream"), ("kh4server+tcp://r:1?rev=1", "rev"),
                     ("kh4server+loop://", "kh4server"), ("tcp://r:1?rev=3", "not 1 or 2"),
                     ("tcp://r:1?rev=1&stream=1", "revision 1 has no streaming")):
        with pytest.raises(HalError, match=why):
            parse_robot_url(bad)


def test_calibration_file_is_checked(tmp_path):
    f = tmp_path / "c.json"
    f.write_text('{"wheel_distance_mm": 104.9, "encoder_scale": 1.01}')
    assert load_calibration(f) == {"wheel_distance_mm": 104.9, "encoder_scale": 1.01}
    for text in ("[]", "{", '{"wheel_distance_mm": 104.9}', '{"wheel_distance_mm": 1e9, "encoder_scale": 1}',
                 '{"wheel_distance_mm": 104.9, "encoder_scale": true}'):
        f.write_text(text)
        with pytest.raises(HalError, match="calibration file"):
            load_calibration(f)


def test_calibration_scales_the_odometry():
    r = Rig(initial_pose=(0, 0, 0), calibration={"encoder_scale": 1.1, "wheel_distance_mm": 100.0})
    b = r.up()
    r.drive_until(200.0, 200.0, lambda s: s.x >= 300.0, 5.0)
    true_x = r.agent.truth()[0]
    assert b.read().x == pytest.approx(true_x * 1.1, rel=1e-3)  # every pulse counts 10 % more
    assert b.robot.wheel_distance_mm == 100.0 and b.info().detail["calibration"]["encoder_scale"] == 1.1


def test_agent_dialect_sends_the_hello_and_reads_every_sensor():
    r = Rig(initial_pose=(0, 0, 0))
    b = r.up()
    r.run(0.6, WheelCommand(100.0, 100.0))
    letters = [c[1] for c in r.agent.commands]
    assert letters[:2] == ["Y", "B"] and {"R", "E", "N", "G", "V", "D"} <= set(letters) and "H" not in letters
    prox, stamp = b.proximity_reading()
    assert prox == (10, 20, 30, 1000, 40, 50, 60, 70) and b.ground() == (900, 910, 920, 930)
    assert stamp == pytest.approx(r.clock.time(), abs=0.6)
    us, us_stamp = b.ultrasonic_reading()
    assert us == (330.0, None, None, None, None) and us_stamp == pytest.approx(r.clock.time(), abs=0.6)
    d = b.info().detail
    assert d["deadman"] is True and d["dialect"] == "agent" and d["agent"]["deadman_ms"] == 250


def test_kh4server_dialect_speaks_only_stock_letters_and_warns(caplog):
    with caplog.at_level(logging.WARNING, logger="hal.khepera4"):
        r = Rig(initial_pose=(0, 0, 0), dialect="kh4server", agent_kw={"dialect": "kh4server"})
    assert "NO DEADMAN" in caplog.text
    b = r.up()
    r.drive_until(200.0, 200.0, lambda s: s.x >= 200.0, 5.0)
    letters = {c[1] for c in r.agent.commands}
    assert letters <= set("BDEGNRV"), letters  # no Y, C, Q, W: the stock server has none
    assert b.read().x == pytest.approx(r.agent.truth()[0], abs=2.0)
    d = b.info().detail
    assert d["deadman"] is False and "no deadman" in d["warning"] and b.has_deadman is False
    assert d["agent"] == {"dialect": "kh4server", "firmware": 0x42, "firmware_version": "E", "firmware_revision": 2}


def test_the_stock_server_keeps_the_wheels_turning_when_the_controller_goes():
    """What the warning is about: kh4server has no deadman, no disconnect stop."""
    r = Rig(initial_pose=(0, 0, 0), dialect="kh4server", agent_kw={"dialect": "kh4server"})
    b = r.up()
    r.run(0.1, WheelCommand(200.0, 200.0))
    r.agent.memory_up = True
    conn = r.agent._memory_conns[0]
    conn.close()  # the controller's link goes away without a last D,0,0
    r.clock.advance(2.0)
    assert r.agent.units == (295, 295)
    b.close()


def test_agent_dialect_refuses_a_stock_server_with_a_clear_message():
    r = Rig(agent_kw={"dialect": "kh4server"})  # tcp://-style URL (agent) but a stock server
    with pytest.raises(RobotDisconnected, match="kh4server"):
        r.backend.configure()


def test_a_revision1_agent_is_detected_and_polled(caplog):
    """A ``tcp://`` URL, revision not given: the agent answers the hello ``Y`` with
    ``z,unknown_command``, so the backend speaks revision 1 on that link: polled every tick
    (``D``, ``H``, ``E``; ``N`` and ``V`` every 0.5 s) although streaming is the default, 8 IR
    values, no ground values, no ultrasonic."""
    with caplog.at_level(logging.INFO, logger="hal.khepera4"):
        r = Rig(initial_pose=(0, 0, 0), stream=None, agent_kw={"dialect": "rev1"})
        b = r.up()
    assert "revision 1" in caplog.text and "no ultrasonic" in caplog.text
    r.drive_until(200.0, 200.0, lambda s: s.x >= 200.0, 5.0)
    letters = [c[1] for c in r.agent.commands]  # what revision 1 parsed (the Y it refused is not there)
    assert letters[0] == "B" and set(letters) == set("BDHENV"), set(letters)
    assert b.read().x == pytest.approx(r.agent.truth()[0], abs=2.0)
    prox, _stamp = b.proximity_reading()
    assert prox == (10, 20, 30, 1000, 40, 50, 60, 70) and b.ground() is None and b.ultrasonic_reading() is None
    assert b.battery() == {"voltage_mv": 7600, "percent": 87, "charging": True}
    d = b.info().detail
    assert d["deadman"] is True and d["streaming"] is False and b.protocol_revision == 1
    assert d["agent"]["protocol"] == 1 and d["agent"]["firmware_version"] == "E" and d["ultrasonic_mm"] is None
    assert d["garbled"] == 0 and d["agent_errors"] == 0 and d["bad_replies"] == 0


def test_revision1_refusals_and_takeover_through_the_backend():
    """Another connection claims the wheels (``C``): the backend's ``D`` get ``z,not_owner``
    (counted in ``refused``, nothing moves) until that owner has been silent for 250 ms; then
    the backend's ``D`` takes control."""
    r = Rig(initial_pose=(0, 0, 0), agent_kw={"dialect": "rev1"})
    b = r.up()
    other = r.agent.memory_transport()
    other.open()
    assert other.request(b"C") == b"c\n"
    r.run(0.2, WheelCommand(100.0, 100.0))
    assert b.stats["refused"] >= 5 and r.agent.units == (0, 0) and "not_owner" in b.info().detail["last_error"]
    r.run(0.2, WheelCommand(100.0, 100.0))
    assert r.agent.units == (147, 147)  # the claimer fell silent: the backend drives


def test_the_revision_asked_is_insisted_on():
    with pytest.raises(RobotDisconnected, match="revision-1 agent"):
        Rig(revision=2, agent_kw={"dialect": "rev1"}).backend.configure()
    with pytest.raises(RobotDisconnected, match="not revision 1"):
        Rig(revision=1).backend.configure()  # a revision-2 agent answers B with b,E,2
    r = Rig(revision=1, initial_pose=(0, 0, 0), agent_kw={"dialect": "rev1"})
    r.up()
    assert r.backend.protocol_revision == 1
    with pytest.raises(HalError, match="revision 1 has no streaming"):
        Khepera4Backend("tcp://127.0.0.1:1?rev=1", stream=True)


def test_revision1_robot_side():
    """Revision 1 as ``sim_robot --protocol rev1`` serves it (the Session of
    sim_robot.protocol_server): ``H`` encoders, ``G,l,r`` sets them (not owner-only), ``N`` 8
    values, ``V`` one reply, ``B`` ``b,1,firmware``, ``z,<reason>`` errors, LF endings; ``D``
    from a non-owner refused, ``C`` claims; the owner silent 250 ms: wheels stopped."""
    clock = ManualClock(start_s=100.0)
    agent = FakeAgent(clock=clock, dialect="rev1")
    a, b = agent.memory_transport(), agent.memory_transport()
    a.open()
    b.open()

    def ask(t, line: str) -> str:
        return t.request(line.encode()).decode("ascii")

    assert ask(a, "G,1000,-1000") == "g\n"
    assert ask(a, "D,100,-100") == "d\n"
    clock.advance(0.1)
    assert ask(a, "H") == "h,2000,-2000\n"  # 1000 + 100 units (1 pulse per 10 ms each) for 0.1 s
    assert ask(b, "E") == "e,100,-100\n"  # reads are served to everyone
    assert ask(b, "D,5,5") == "z,not_owner\n" and agent.units == (100, -100)
    assert ask(b, "G,0,0") == "g\n"  # revision 1: only D needs the ownership
    n = ask(a, "N").strip().split(",")
    assert n[0] == "n" and [int(v) for v in n[1:]] == [10, 20, 30, 1000, 40, 50, 60, 70]
    assert ask(a, "V") == "v,7600,87,1\n" and ask(a, "B") == "b,1,66\n"
    for line, reason in (("Y", "unknown_command"), ("R", "unknown_command"), ("W,1", "unknown_command"),
                         ("X", "unknown_command"), ("d,1,1", "unknown_command"), ("D,1", "bad_args"),
                         ("G", "bad_args"), ("V,0", "bad_args"), ("", "bad_args"), ("E" * 200, "line_too_long")):
        assert ask(a, line) == f"z,{reason}\n", line
    assert ask(a, "E\r") == "e,100,-100\n"  # CR LF: one line
    clock.advance(0.3)  # the owner falls silent past the deadman
    assert ask(a, "E") == "e,0,0\n" and agent.deadman_trips == 1
    assert ask(b, "C") == "c\n"  # claims the wheels
    assert ask(a, "D,1,1") == "z,not_owner\n" and ask(b, "D,7,7") == "d\n" and agent.units == (7, 7)


def test_fault_hooks_drop_and_slow_replies():
    agent = FakeAgent().start()
    try:
        b = Khepera4Backend(f"tcp://127.0.0.1:{agent.port}", initial_pose=(0, 0, 0), timeout_s=0.1)
        b.connect()
        b.activate()
        assert wait_for(lambda: b.read() is not None, 2.0)
        agent.inject("drop")
        assert wait_for(lambda: b.stats["disconnects"] >= 1, 2.0)
        assert wait_for(lambda: b.connected and b.stats["reconnects"] >= 1, 3.0)
        agent.faults.delay_s = 0.15  # slower than the backend's 0.1 s timeout
        assert wait_for(lambda: b.stats["timeouts"] >= 1, 3.0)
        agent.faults.delay_s = 0.0
        assert wait_for(lambda: b.connected, 3.0)
        b.close()
    finally:
        agent.close()


@pytest.mark.parametrize("query,stream", [("?stream=0", False), ("", True)])
def test_streaming_and_polled_odometry_over_tcp(query, stream):
    """Revision 2 streams by default; ``?stream=0`` polls."""
    agent = FakeAgent().start()
    try:
        b = Khepera4Backend(f"tcp://127.0.0.1:{agent.port}{query}", initial_pose=(0, 0, 0))
        b.connect()
        b.activate()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            b.write(WheelCommand(300.0, 300.0))
            time.sleep(0.02)
        b.write(WheelCommand(0.0, 0.0))
        time.sleep(0.2)
        s = b.read()
        d = b.info().detail
        b.close()
        assert s.x == pytest.approx(agent.truth()[0], abs=3.0) and math.isfinite(s.theta)
        assert d["streaming"] is stream
        if stream:
            assert d["stream_lines"] > 50 and d["agent"]["stream_ms"] == [10, 20, 100]
            letters = {c[1] for c in agent.commands}
            assert "W" in letters
        else:
            assert d["stream_lines"] == 0
        assert d["garbled"] == 0 and d["bad_replies"] == 0
    finally:
        agent.close()


@pytest.mark.integration
def test_sim_backend_keeps_the_newest_sensor_readings_with_their_stamps():
    from hal.sim import SimBackend
    from tests.support.procs import free_port, start_sim_robot

    port = free_port()
    prefix = f"sens{port}"
    with start_sim_robot(port, ["--prefix", prefix]):
        import zenoh

        from hal.zenoh_config import make_config

        session = zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{port}"]))
        try:
            b = SimBackend(session=session, prefix=prefix)
            b.connect()
            assert wait_for(lambda: b.ultrasonic_reading() is not None and b.proximity_reading() is not None, 5.0)
            ranges, stamp = b.ultrasonic_reading()
            values, pstamp = b.proximity_reading()
            assert len(ranges) == 5 and len(values) == 8 and b.proximity() == values
            assert abs(stamp - time.time()) < 2.0 and abs(pstamp - time.time()) < 2.0
            b.close()
        finally:
            session.close()
