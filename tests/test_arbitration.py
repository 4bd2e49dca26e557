"""Issue 9 with the real processes (sim_robot + service over loopback Zenoh and HTTP):

* one controller at a time: a second program publishing on ``khepera/cmd/wheels`` cannot drive
  the idle robot while the service is up (moves < 5 mm), it is refused on ``khepera/cmd/refused``
  and the service reports ``foreign_command`` (GET /robot and ``khepera/robot/alarm``); once the
  service is SIGKILLed, its ownership lapses after the deadman and the takeover is reported
  (``controller`` in ``khepera/odom``);
* an explicit takeover by another controller: the service reports ``command_refused`` and
  ``uncommanded_motion``;
* a flood of malformed odometry (one local peer, bounded: 3 s) costs counted drops, not the mission;
* a nested / huge / garbage sample on every key the live feed subscribes to does not stop /ws/live.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time

import pytest
from websockets.sync.client import connect

from tests.support.procs import ROOT, JsonCollector, python_env, query_json, wait_for
from tests.support.stack import OPEN_MAP, START, sim_and_service, wait_terminal

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


class Publisher:
    """Publishes wheel commands as another program would, at ``hz`` in a thread."""

    def __init__(self, session, key="khepera/cmd/wheels", controller="intruder", vl=300.0, vr=300.0,
                 takeover=False, hz=20.0) -> None:
        self.pub = session.declare_publisher(key)
        self.doc = {"vl": vl, "vr": vr, "controller": controller}
        if takeover:
            self.doc["takeover"] = True
        self.hz = hz
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(1.0 / self.hz):
            self.sent += 1
            self.pub.put(json.dumps({"stamp": time.time(), "seq": self.sent, **self.doc}))

    def __enter__(self) -> "Publisher":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.pub.undeclare()


def _truth(st) -> tuple[float, float]:
    t = query_json(st.session, "khepera/sim/pose")
    return t["x"], t["y"]


def _alarm(client, code):
    return next((a for a in client.get("/robot").json()["alarms"] if a["code"] == code), None)


def test_a_second_publisher_cannot_drive_the_idle_robot_and_is_reported(tmp_path):
    with sim_and_service(tmp_path, observe=("sim",)) as st:
        st.set_sim_pose(START)
        time.sleep(0.3)
        refused = JsonCollector(st.session, "khepera/cmd/refused")
        alarms = JsonCollector(st.session, "khepera/robot/alarm")
        odom = st.collector("odom")
        me = st.client.get("/robot").json()["controller_id"]
        assert me.startswith("service-")
        x0, y0 = _truth(st)
        with Publisher(st.session):
            time.sleep(1.5)
            x1, y1 = _truth(st)
            moved = math.hypot(x1 - x0, y1 - y0)
            print(f"\nforeign publisher for 1.5 s at 300 mm/s: robot moved {moved:.2f} mm")
            assert moved < 5.0
            assert refused.wait_until(lambda d: d["controller"] == "intruder" and d["owner"] == me
                                      and d["reason"] == "not_owner", 2.0)
            n_refused = len(refused.docs())
            assert n_refused <= 5 * 1.5 + 3  # at most 5 a second per refused controller
            alarm = _alarm(st.client, "foreign_command")
            assert alarm is not None and alarm["active"] and "intruder" in alarm["message"]
            assert alarms.wait_until(lambda d: d["code"] == "foreign_command" and d["active"], 2.0)
            assert odom.latest()["controller"] == me
            # the service dies: the robot is already stopped (deadman), and the ownership lapses
            # after 0.25 s: the foreign controller now legitimately drives, and that is reported
            t_kill = time.monotonic()
            st.service.send_signal(signal.SIGKILL)
            taken = odom.wait_until(lambda d: d.get("controller") == "intruder", 3.0, since=t_kill)
            assert taken is not None
            first = next(t for t, _, d in odom.samples if t >= t_kill and d.get("controller") == "intruder")
            print(f"takeover reported {1e3 * (first - t_kill):.0f} ms after the service was killed")
            # not before the owner has been silent past the deadman: its last hold command was at
            # most 100 ms before the kill, so the takeover comes at least 150 ms after it
            assert first - t_kill >= 0.1
            assert any("now drives the wheels" in line and "intruder" in line for line in
                       wait_for(lambda: [ln for ln in st.sim.stderr_lines if "intruder" in ln], 2.0))
        refused.close()
        alarms.close()


def test_an_explicit_takeover_raises_command_refused_and_uncommanded_motion(tmp_path):
    with sim_and_service(tmp_path, observe=("sim", "service")) as st:
        st.set_sim_pose(START)
        time.sleep(1.5)  # past the braking allowance: the service holds the idle robot
        assert st.client.get("/robot").json()["alarms"] == []
        odom = st.collector("odom")
        with Publisher(st.session, controller="teleop", vl=150.0, vr=150.0, takeover=True):
            assert odom.wait_until(lambda d: d.get("controller") == "teleop" and d["vl"] > 100, 3.0)
            ok = wait_for(lambda: all(_alarm(st.client, c) for c in
                                      ("foreign_command", "command_refused", "uncommanded_motion")), 4.0, 0.1)
            assert ok, st.client.get("/robot").json()["alarms"]
            assert "teleop" in _alarm(st.client, "command_refused")["message"]
        # the foreign controller stopped: the service holds the wheels again, the robot stops
        assert odom.wait_until(lambda d: (d.get("controller") or "").startswith("service-") and d["vl"] == 0.0, 3.0,
                               since=time.monotonic())
        time.sleep(2.6)
        assert not _alarm(st.client, "uncommanded_motion")["active"]


@pytest.mark.serial
def test_the_deadman_fires_when_the_service_dies_although_a_foreign_publisher_keeps_sending(tmp_path):
    """Mission at 400 mm/s, a foreign program publishing 150 mm/s all along (refused); SIGKILL
    of the service: its commands stop, the foreign ones do not feed the deadman, so the robot
    stops at once (emergency brake) 250 ms later; only then may the foreign controller take
    over (from standstill, reported in the odometry)."""
    from tests.support.stack import start_cruising

    with sim_and_service(tmp_path, observe=("sim",)) as st:
        odom = st.collector("odom")
        start_cruising(st, 400.0)
        with Publisher(st.session, vl=150.0, vr=150.0):
            time.sleep(0.5)
            assert odom.latest()["vl"] > 380.0  # the foreign commands were refused: still at cruise
            t_kill = time.monotonic()
            st.service.send_signal(signal.SIGKILL)
            assert odom.wait_until(lambda d: d.get("controller") == "intruder", 3.0, since=t_kill)
            time.sleep(0.2)
            after = [d for t, _, d in odom.samples if t >= t_kill]
        slowest = min(max(abs(d["vl"]), abs(d["vr"])) for d in after)
        print(f"\nslowest wheel speed after the kill: {slowest:.1f} mm/s (from 400, foreign at 150)")
        assert slowest < 100.0  # braked by the deadman, not ramped down to the foreign 150 mm/s


def test_the_issues_odometry_sample_does_not_change_the_commanded_wheels(tmp_path):
    """Cruising straight; one peer publishes the issue's sample (50 seq behind, stamped 1 h
    ahead, 100 mm off) ten times, 7 ms apart (so that some arrive just before a control tick):
    the wheel commands do not react (on main the wheel-speed
    difference jumped from 0 to 343 mm/s), and /robot counts the rejections."""
    from tests.support.stack import start_cruising

    with sim_and_service(tmp_path, observe=("sim", "service")) as st:
        cmds = st.collector("cmd/wheels")
        odom = st.collector("odom")
        start_cruising(st, 300.0)
        time.sleep(0.5)
        last = odom.latest()
        t_bad = time.monotonic()
        pub = st.session.declare_publisher("khepera/odom")
        bad = {**last, "seq": last["seq"] - 50, "stamp": time.time() + 3600.0,
               "x": last["x"] - 100.0 * math.sin(last["theta"]), "y": last["y"] + 100.0 * math.cos(last["theta"])}
        for _ in range(10):
            pub.put(json.dumps(bad))
            time.sleep(0.007)
        time.sleep(0.3)
        pub.undeclare()
        before = [abs(d["vr"] - d["vl"]) for t, _, d in cmds.samples if t_bad - 0.4 <= t < t_bad]
        after = [abs(d["vr"] - d["vl"]) for t, _, d in cmds.samples if t >= t_bad]
        print(f"\n|vr - vl| before {max(before):.1f} mm/s, after the bad samples {max(after):.1f} mm/s")
        assert after and max(after) < max(before) + 10.0
        assert st.client.get("/robot").json()["odometry_rejected"]["future"] >= 10


def test_a_mission_whose_robot_is_taken_over_fails_command_refused(tmp_path):
    from tests.support.stack import start_cruising

    with sim_and_service(tmp_path, observe=("sim",)) as st:
        mid = start_cruising(st, 300.0)
        t0 = time.monotonic()
        with Publisher(st.session, controller="teleop", vl=0.0, vr=0.0, takeover=True):
            doc = wait_terminal(st.client, mid, 5.0)
            took = time.monotonic() - t0
        print(f"\nmission failed {1e3 * took:.0f} ms after the takeover began: {doc['error']}")
        assert doc["state"] == "failed" and doc["error"]["code"] == "command_refused", doc
        assert "teleop" in doc["error"]["message"]
        assert _alarm(st.client, "command_refused") is not None


_FLOOD = r"""
import sys, time, zenoh
from hal.zenoh_config import make_config
port, seconds, limit = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
s = zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{port}"], multicast=False))
pub = s.declare_publisher("khepera/odom")
junk = [b"{not json", b"[" * 2000, b'{"x": NaN, "y": 0, "theta": 0}', b'{"x": 1e999, "y": 0, "theta": 0}',
        b'{"seq": 1, "x": 0, "y": 0, "theta": 0, "vl": 1e308, "vr": -1e308}']
n, t0 = 0, time.monotonic()
while time.monotonic() - t0 < seconds and n < limit:
    pub.put(junk[n % len(junk)])
    n += 1
print(n, time.monotonic() - t0, flush=True)
s.close()
"""


@pytest.mark.serial  # a load generator (~200 000 samples/s): it would starve the other workers' missions
def test_a_flood_of_malformed_odometry_costs_drops_not_the_mission(tmp_path):
    with sim_and_service(tmp_path, observe=("sim",)) as st:
        st.set_sim_pose(START)
        r = st.client.post("/missions", json={"map": OPEN_MAP, "goal": {"x": 1400, "y": 1200}, "speed_mm_s": 300})
        assert r.status_code == 201, r.text
        mid = r.json()["id"]
        wait_terminal(st.client, mid, 10, states=("running",))
        # one local peer floods khepera/odom for 3 s (bounded to 1 000 000 samples)
        flood = subprocess.run([sys.executable, "-c", _FLOOD, str(st.zenoh_port), "3", "1000000"],
                               capture_output=True, text=True, timeout=30, env=python_env(), cwd=str(ROOT))
        assert flood.returncode == 0, flood.stderr
        n, seconds = flood.stdout.split()
        stats = st.client.get("/control/stats", params={"window_s": 5}).json()
        doc = wait_terminal(st.client, mid, 60)
        rejected = st.client.get("/robot").json()["odometry_rejected"]
        print(f"\nflood: {n} samples in {float(seconds):.1f} s ({int(n) / float(seconds):.0f}/s); "
              f"rejected {rejected}; control period max {stats['period_ms']['max']:.1f} ms "
              f"(p99 {stats['period_ms']['p99']:.1f}); mission {doc['state']}")
        assert doc["state"] == "succeeded", doc
        assert rejected["malformed"] + rejected["impossible"] > 1000


@pytest.mark.parametrize("key", ["khepera/mission/state", "khepera/mission/path", "khepera/control/telemetry",
                                 "khepera/odom"])
def test_the_live_feed_survives_a_bad_sample_on_every_key(tmp_path, key):
    with sim_and_service(tmp_path, observe=("service",)) as st:
        url = st.url.replace("http://", "ws://") + "/ws/live"
        with connect(url, open_timeout=5) as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "hello"
            pub = st.session.declare_publisher(key)
            big = b"x" * (40 * 1024 * 1024) if key != "khepera/odom" else b"y" * 10_000
            # the deeply nested one last: it is then the newest sample of its key
            for junk in (big, b"\xff" * 1000, b'{"x": NaN}', b"[" * 100_000, b'{"a":' * 5000 + b"1" + b"}" * 5000):
                pub.put(junk)
            time.sleep(0.5)
            frames = []
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                m = json.loads(ws.recv(timeout=2))
                if m["type"] == "frame":
                    frames.append(m)
            assert len(frames) >= 10
            assert frames[-1]["pose"] is not None and frames[-1]["robot"]["connected"]
            pub.undeclare()
        # and a new client is served too
        with connect(url, open_timeout=5) as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "hello"
            assert json.loads(ws.recv(timeout=5))["type"] == "frame"


# -- the line protocol's rule, in process ------------------------------------------------------------
def _line(port):
    import socket

    sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)

    def ask(line: bytes) -> bytes:
        sock.sendall(line)
        buf = b""
        while not buf.endswith(b"\n"):
            data = sock.recv(4096)
            if not data:
                raise ConnectionError("closed")
            buf += data
        return buf
    return sock, ask


def test_arbiter_rule():
    from sim_robot.sim import Arbiter

    a = Arbiter(0.25)
    assert a.request("svc", 0.0) == (True, None)
    assert a.request("other", 0.1) == (False, "svc")
    assert a.request("svc", 0.2) == (True, "svc")
    assert a.request("other", 0.4) == (False, "svc")  # 0.2 s of silence: not yet
    assert a.request("other", 0.46) == (True, "svc")  # silent past the deadman: taken over
    assert a.request("svc", 0.5, takeover=True) == (True, "other")  # an explicit takeover
    assert a.owner(0.6) == "svc" and a.owner(0.8) is None
    assert a.release("svc") and a.request("x", 0.81) == (True, None)


def test_the_khepera4_backend_reports_not_owner_and_the_fake_agent_follows_the_rule():
    import math as _math

    from hal.base import WheelCommand
    from hal.khepera4 import Khepera4Backend
    from tests.support.fake_agent import FakeAgent

    with FakeAgent().start() as agent:
        sock, ask = _line(agent.port)
        try:
            assert ask(b"D,100,100\n") == b"d\r\n"  # this connection owns the wheels
            b = Khepera4Backend(f"tcp://127.0.0.1:{agent.port}")
            try:
                b.connect()
                b.activate()
                b.write(WheelCommand(300.0, 300.0))
                for _ in range(8):  # keep the owner alive while the backend is refused
                    time.sleep(0.05)
                    assert ask(b"D,100,100\n") == b"d\r\n"
                assert agent.units == (100, 100)  # the backend moved nothing
                assert agent.refused > 0
                assert "not_owner" in str(b.info().detail)  # reported as a refused command
                assert ask(b"C\n") == b"c\r\n" and agent.units == (0, 0)  # a claim zeroes the wheels
            finally:
                b.close()
        finally:
            sock.close()
        assert not _math.isnan(agent.truth()[0])
