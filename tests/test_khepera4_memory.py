"""The khepera4 backend over the in-memory transport (hal.transport.MemoryTransport) to the fake
agent, on a manual clock: no socket, no thread, no sleep. The test steps the backend's schedule
(PollingBackend.step) and moves the clock; the fake agent's ideal robot moves with the same
clock, so every figure is exact and nothing depends on the machine's load.

The real-socket and pty tests of tests/test_khepera4.py prove the transports themselves.
"""

from __future__ import annotations

import math

import pytest

from hal.base import HalError, IllegalTransition, Lifecycle, RobotDisconnected, WheelCommand
from hal.khepera4 import Khepera4Backend
from hal.protocol import INT32_MAX, encode_set_speed, parse_reply
from hal.transport import LinkTimeout, MemoryTransport
from nav.clock import ManualClock
from tests.support.fake_agent import FakeAgent

pytestmark = pytest.mark.timeout(30)


class Rig:
    """A fake agent and a khepera4 backend in memory, on one manual clock."""

    def __init__(self, agent_kw: dict | None = None, **kw) -> None:
        self.clock = ManualClock(start_s=100.0)
        self.agent = FakeAgent(clock=self.clock, **(agent_kw or {}))
        kw.setdefault("odom_hz", 50.0)
        kw.setdefault("stream", False)  # a memory connection only answers requests: nothing is pushed
        self.backend = Khepera4Backend(self.agent.memory_transport(), clock=self.clock, threaded=False, **kw)

    def run(self, seconds: float, write: WheelCommand | None = None, every_s: float = 0.02) -> None:
        """Step the backend's schedule for ``seconds`` of clock time; with ``write``, the
        controller writes that command every ``every_s`` (a control loop)."""
        b, clock = self.backend, self.clock
        end = clock.monotonic() + seconds
        next_write = clock.monotonic()
        for _ in range(1_000_000):
            now = clock.monotonic()
            if write is not None and now >= next_write:
                b.write(write)
                next_write = now + every_s
            due = b.step()
            if write is not None:
                due = min(due, next_write)
            if due >= end:
                clock.set(end)
                b.step()
                return
            if due > now:
                clock.set(due)
        raise AssertionError("the schedule did not advance")

    def step_until(self, pred, max_steps: int = 1000) -> None:
        """Step the schedule (the clock jumping to each due time) until ``pred()``."""
        for _ in range(max_steps):
            if pred():
                return
            due = self.backend.step()
            if due > self.clock.monotonic():
                self.clock.set(due)
        raise AssertionError("never happened")

    def drive_until(self, vl: float, vr: float, until, max_s: float) -> None:
        end = self.clock.monotonic() + max_s
        while self.clock.monotonic() < end:
            self.run(0.02, WheelCommand(vl, vr))
            s = self.backend.read()
            if s is not None and until(s):
                break
        self.backend.write(WheelCommand(0.0, 0.0))
        self.run(0.1)

    def up(self) -> Khepera4Backend:
        self.backend.configure()
        self.backend.activate()
        self.run(0.0)
        return self.backend


@pytest.fixture
def rig():
    r = Rig()
    try:
        yield r
    finally:
        r.backend.close()


def test_memory_transport_basics():
    replies = iter([b"h,1,2\n", None, b"h," + b"9" * 300 + b"\n", b"h,3", b""])
    t = MemoryTransport(lambda: (lambda line: next(replies)), timeout_s=0.1, name="x")
    assert t.describe() == "memory://x" and not t.is_open
    with pytest.raises(RobotDisconnected):
        t.request(b"H")
    t.open()
    assert t.request(b"H") == b"h,1,2\n"
    with pytest.raises(LinkTimeout):  # no reply: at once, not after 0.1 s of waiting
        t.request(b"H")
    assert not t.is_open
    t.open()
    from hal.protocol import ProtocolError

    with pytest.raises(ProtocolError):
        t.request(b"H")  # oversized
    with pytest.raises(LinkTimeout):
        t.request(b"H")  # half a line never completes

    def refuse():
        raise ConnectionRefusedError("nobody")

    with pytest.raises(RobotDisconnected, match="nobody"):
        MemoryTransport(refuse).open()

    def peer(line):
        raise ConnectionResetError("reset")

    t = MemoryTransport(lambda: peer)
    t.open()
    with pytest.raises(RobotDisconnected, match="closed by the peer"):
        t.request(b"H")
    assert not t.is_open


def test_commands_are_sent_in_firmware_units(rig):
    b = rig.up()
    b.write(WheelCommand(200.0, 200.0))
    rig.run(0.02)
    assert rig.agent.units == (295, 295)
    b.write(WheelCommand(-200.0, 100.0))
    rig.run(0.02)
    assert rig.agent.units == (-295, 147)
    b.write(WheelCommand(5000.0, -5000.0))  # beyond 1000 mm/s: clamped per wheel to 1474 units
    rig.run(0.02)
    assert rig.agent.units == (1474, -1474) and b.info().detail["sent_units"] == [1474, -1474]
    with pytest.raises(HalError):
        b.write(WheelCommand(math.nan, 0.0))
    b.write(WheelCommand(0.0, 0.0))
    rig.run(0.02)
    assert rig.agent.units == (0, 0)


def test_odometry_straight_one_metre_matches_truth(rig):
    b = rig.up()
    rig.drive_until(800.0, 800.0, lambda s: s.x >= 1000.0, 4.0)
    s = b.read()
    tx, ty, tth = rig.agent.truth()
    assert 1000.0 <= tx < 1100.0
    assert s.x == pytest.approx(tx, abs=0.05) and abs(s.y - ty) < 1e-6 and abs(s.theta - tth) < 1e-9
    left, right = rig.agent.distance_mm()
    assert s.x == pytest.approx((left + right) / 2, abs=0.05)  # exact dead reckoning of the counters


def test_odometry_turn_and_arc(rig):
    b = rig.up()
    rig.drive_until(-150.0, 150.0, lambda s: s.theta >= 1.5, 3.0)
    rig.drive_until(150.0, 300.0, lambda s: s.x <= -120.0, 3.0)
    s = b.read()
    tx, ty, tth = rig.agent.truth()
    assert math.hypot(s.x - tx, s.y - ty) < 0.5
    assert abs(math.remainder(s.theta - tth, 2 * math.pi)) < 1e-3


def test_one_sample_per_tick_on_the_clock():
    r = Rig(odom_hz=100.0)
    try:
        b = r.backend
        assert b.read() is None
        r.up()
        b.write(WheelCommand(100.0, 300.0))
        r.run(0.02)
        s1 = b.read()
        r.run(0.1)
        s2 = b.read()
        assert s2.seq == s1.seq + 10  # 100 Hz, exactly: the schedule is the clock's
        assert 0.0 <= r.clock.monotonic() - s2.monotonic < 0.01 + 1e-9  # the last tick's time
        assert s2.stamp == pytest.approx(r.clock.time())
        assert s2.vl == pytest.approx(147 * 0.6781) and s2.vr == pytest.approx(442 * 0.6781)
        assert s2.v == pytest.approx((s2.vl + s2.vr) / 2) and s2.w == pytest.approx((s2.vr - s2.vl) / 105.4)
        info = b.info()
        assert info.name == "khepera4" and info.connected and info.detail["lifecycle"] == "active"
        assert info.detail["agent"]["firmware_version"] == "E" and info.detail["agent"]["protocol"] == 2
        assert b.proximity() == (10, 20, 30, 1000, 40, 50, 60, 70)
        assert b.battery() == {"voltage_mv": 7600, "percent": 87, "charging": True}
        n_aux = sum(1 for _, letter, _ in r.agent.commands if letter == "N")
        r.run(1.0)
        assert sum(1 for _, letter, _ in r.agent.commands if letter == "N") == n_aux + 2  # every 0.5 s
        counts = b.odometry_counts()
        assert counts["accepted"] == b.stats["samples"] and sum(counts["rejected"].values()) == 0
    finally:
        r.backend.close()


def test_encoder_counters_wrap_around():
    r = Rig(agent_kw={"start_counts": (INT32_MAX - 3000, INT32_MAX - 3000)})
    try:
        b = r.up()
        r.drive_until(500.0, 500.0, lambda s: s.x >= 200.0, 2.0)
        assert r.agent.encoders()[0] < 0  # the counters did wrap
        assert b.read().x == pytest.approx(r.agent.truth()[0], abs=0.05)
        assert b.stats["rebaselines"] == 0
    finally:
        r.backend.close()


def test_pose_unknown_until_set_and_reset_pose(rig):
    got = []
    b = rig.backend
    b.on_sample = got.append
    assert not b.pose_known
    rig.up()
    assert (b.read().x, b.read().y, b.read().theta) == (0.0, 0.0, 0.0)
    assert b.info().detail["pose_known"] is False
    seq = b.read().seq
    assert b.reset_pose(200.0, 0.0, 7.0) == (200.0, 0.0, pytest.approx(7.0 - 2 * math.pi))
    assert b.pose_known and b.info().detail["pose_known"] is True
    s = b.read()  # at once, not at the next sample
    assert s.seq == seq + 1 and s.x == 200.0 and got[-1] is s
    rig.drive_until(200.0, 200.0, lambda s: s.x > 250.0, 2.0)
    s = b.read()
    assert s.x > 250.0 and abs(s.y + (s.x - 200.0) * math.tan(2 * math.pi - 7.0)) < 1e-6
    # the jump of the reset did not count as impossible odometry: the guard started a new track
    assert sum(b.odometry_counts()["rejected"].values()) == 0
    assert b.set_pose(1.0, 2.0, 0.0) == (1.0, 2.0, 0.0)  # the SetsPose ability
    with pytest.raises(HalError):
        b.reset_pose(math.nan, 0.0, 0.0)
    with pytest.raises(HalError):
        Khepera4Backend(rig.agent.memory_transport(), initial_pose=(0.0, math.inf, 0.0))


def test_initial_pose():
    r = Rig(initial_pose=(100.0, 200.0, math.pi / 2))
    try:
        assert r.backend.pose_known
        b = r.up()
        assert (b.read().x, b.read().y) == (100.0, 200.0) and b.read().theta == pytest.approx(math.pi / 2)
    finally:
        r.backend.close()


def test_inactive_holds_the_wheels_and_close_stops_them(rig):
    b = rig.backend
    b.configure()
    rig.run(0.1)
    with pytest.raises(HalError, match="not active"):
        b.write(WheelCommand(300.0, 300.0))
    assert {a for _, a in rig.agent.speed_commands()} == {(0, 0)}  # held at zero while inactive
    b.activate()
    b.write(WheelCommand(300.0, 300.0))
    rig.run(0.02)
    assert rig.agent.units == (442, 442)
    b.deactivate()
    rig.run(0.02)
    assert rig.agent.units == (0, 0) and b.lifecycle is Lifecycle.INACTIVE
    b.activate()
    b.write(WheelCommand(300.0, 300.0))
    rig.run(0.02)
    b.close()
    assert rig.agent.speed_commands()[-1][1] == (0, 0) and rig.agent.units == (0, 0)
    assert not b.connected and b.lifecycle is Lifecycle.FINALIZED
    b.close()  # idempotent
    with pytest.raises(IllegalTransition):
        b.configure()


def test_stale_command_is_replaced_by_zero_after_the_timeout():
    r = Rig(command_timeout_s=0.15)
    try:
        b = r.up()
        b.write(WheelCommand(300.0, 300.0))  # and then the controller hangs
        r.run(0.14)
        assert r.agent.units == (442, 442)
        r.run(0.04)  # the next tick after 0.15 s
        assert r.agent.units == (0, 0)
        assert b.connected and b.command == WheelCommand(300.0, 300.0)  # polling goes on
    finally:
        r.backend.close()


def test_every_sample_goes_to_the_listener_and_a_failing_one_is_counted(rig):
    got = []
    b = rig.backend
    b.on_sample = lambda s: got.append(s.to_odom())
    rig.up()
    b.write(WheelCommand(100.0, 100.0))
    rig.run(0.1)
    assert len(got) == b.stats["samples"] == 6  # the first tick and five more at 50 Hz
    assert set(got[-1]) == {"stamp", "seq", "x", "y", "theta", "v", "w", "vl", "vr"}
    assert all(b2["seq"] > a2["seq"] for a2, b2 in zip(got, got[1:]))

    def broken(_state):
        raise RuntimeError("listener bug")

    b.on_sample = broken
    rig.run(0.1)
    assert b.stats["listener_errors"] == 5 and b.connected


def test_garbled_replies_are_counted_and_skipped(rig):
    b = rig.up()
    for kind in ("noise", "wrong_letter", "nonint", "oversized", "noise"):
        rig.agent.inject(kind)
    b.write(WheelCommand(300.0, 300.0))
    rig.run(0.2)
    assert b.stats["garbled"] == 5 and b.stats["bad_replies"] == 5 and b.connected
    rig.drive_until(300.0, 300.0, lambda s: s.x >= 150.0, 2.0)
    assert b.read().x == pytest.approx(rig.agent.truth()[0], abs=0.05)
    assert "protocol" in (b.info().detail["last_error"] or "")


def test_persistent_garbage_is_a_lost_link_reopened_at_once():
    r = Rig(max_consecutive_errors=3)
    try:
        b = r.up()
        r.agent.inject("noise", 3)
        r.run(0.1)
        assert b.stats["disconnects"] == 1 and b.stats["reconnects"] == 1 and b.connected
        assert r.agent.connections == 2
    finally:
        r.backend.close()


def test_dropped_link_is_reopened_at_once_and_starts_from_zero(rig):
    b = rig.up()
    b.write(WheelCommand(200.0, 200.0))
    rig.run(0.02)
    assert rig.agent.units == (295, 295)
    rig.agent.drop()  # the agent stops the wheels of a closed connection
    rig.step_until(lambda: not b.link_up)  # the next tick finds the link closed: lost ...
    t = rig.clock.monotonic()
    assert b.stats["disconnects"] == 1 and "connection closed" in b.info().detail["disconnect_reason"]
    assert b.step() == t  # ... and reopened at the same instant (the backoff is for failures)
    assert b.link_up and b.stats["reconnects"] == 1 and rig.clock.monotonic() == t
    rig.run(0.1)
    assert rig.agent.units == (0, 0)  # after a reconnect the wheels wait for a new command
    b.write(WheelCommand(200.0, 200.0))
    rig.run(0.02)
    assert rig.agent.units == (295, 295)


def test_agent_gone_reconnect_backoff_sequence(rig):
    b = rig.up()
    rig.agent.memory_up = False
    rig.agent.drop()
    rig.step_until(lambda: not b.link_up)
    attempts = []
    for _ in range(8):
        due = b.step()
        attempts.append(round(due - rig.clock.monotonic(), 6))
        rig.clock.set(due)
    # after the loss: one attempt at once, then 0.1 s doubling up to backoff_max_s (2 s)
    assert attempts == [0.1, 0.2, 0.4, 0.8, 1.6, 2.0, 2.0, 2.0]
    assert not b.connected and b.stats["reconnect_failures"] == 8
    assert "reconnect failed" in b.info().detail["last_error"]
    assert b.info().detail["disconnected_for_s"] == pytest.approx(0.1 + 0.2 + 0.4 + 0.8 + 1.6 + 2.0 * 3)
    with pytest.raises(RobotDisconnected):
        b.write(WheelCommand(100.0, 100.0))
    rig.agent.memory_up = True
    rig.run(2.1)
    assert b.connected and b.stats["reconnects"] == 1 and b.info().detail["disconnected_for_s"] is None
    # a success resets the backoff: the next loss retries after 0.1 s again
    rig.agent.memory_up = False
    rig.agent.drop()
    rig.step_until(lambda: not b.link_up)
    assert round(b.step() - rig.clock.monotonic(), 6) == 0.1


def test_silent_agent_is_a_timeout_and_recovers(rig):
    b = rig.up()
    rig.agent.silent = True
    rig.run(0.02)
    assert not b.link_up and b.info().detail["timeouts"] >= 1
    rig.agent.silent = False
    rig.run(0.5)
    assert b.connected


def test_refused_commands_are_counted_not_owner():
    """Another connection owns the wheels: the agent answers ``$,not_owner``; the backend
    counts the refusal, keeps polling, and moved nothing."""
    r = Rig()
    try:
        other = r.agent.memory_transport()
        other.open()
        assert parse_reply(other.request(encode_set_speed(100, 100)), "d") == ()
        b = r.up()
        for _ in range(5):
            b.write(WheelCommand(300.0, 300.0))
            r.run(0.1)
            other.request(encode_set_speed(100, 100))  # the owner stays alive
        assert r.agent.units == (100, 100)
        assert b.stats["refused"] >= 25 and b.connected
        assert "not_owner" in b.info().detail["last_error"]
        other.close()  # the owner leaves: its wheels stop, the backend may drive
        b.write(WheelCommand(300.0, 300.0))
        r.run(0.04)
        assert r.agent.units == (442, 442)
    finally:
        r.backend.close()


def test_configure_fails_fast_or_waits_for_the_robot():
    r = Rig()
    r.agent.memory_up = False
    with pytest.raises(RobotDisconnected, match="cannot reach"):
        r.backend.configure()
    assert r.backend.lifecycle is Lifecycle.UNCONFIGURED and r.backend.info().detail["last_error"]
    r.agent.memory_up = True
    r.backend.configure()  # may be retried
    assert r.backend.link_up
    r.backend.close()

    w = Rig(wait_for_link=True)
    try:
        w.agent.memory_up = False
        w.backend.configure()  # the service's way: configured, trying in the background
        w.backend.activate()
        assert w.backend.lifecycle is Lifecycle.ACTIVE and not w.backend.link_up
        w.run(0.25)
        assert not w.backend.connected
        w.agent.memory_up = True
        w.run(0.5)
        assert w.backend.connected and w.backend.stats["reconnects"] == 0
    finally:
        w.backend.close()
