"""The C robot agent (agent/, protocol revision 2, and revision 1 with ``--protocol 1``) end to
end: the real binary, built with
``-fsanitize=address,undefined`` against the fake motor board (agent/fake), driven over real
TCP on loopback and over a pty (the serial transport), the fake board's truth pose read from its
truth file. Every agent is stopped with SIGTERM at the end of its test and must exit 0 with no
sanitizer report (a report, or a leak, makes the exit code 86 and fails the test).

Protocol: docs/agent-protocol.md.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import re
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.support.procs import ROOT, managed_process, wait_for

pytestmark = pytest.mark.integration

AGENT_DIR = ROOT / "agent"
AGENT_BIN = AGENT_DIR / "build" / "khepera-agent-asan"
READY = re.compile(r"^khepera-agent ready: protocol (\d+), tcp ([0-9.]+|off):(\d+)")
PULSE_MM = 0.006781  # mm per encoder pulse
WHEEL_DISTANCE_MM = 105.4
SANITIZER_ENV = {
    "ASAN_OPTIONS": "detect_leaks=1:exitcode=86:abort_on_error=0:halt_on_error=1",
    "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1:exitcode=86",
}
WORLD = """# test world: one post ahead, one wall on the left (mm)
pose 0 0 0
circle 170 0 30
wall -500 400 2000 400
ground 900
"""


@pytest.fixture(scope="session")
def agent_bin() -> Path:
    """The sanitized agent, rebuilt with the system compiler (`make -B -C agent asan`: always
    compiled, so that a warning cannot hide behind an up-to-date binary)."""
    res = subprocess.run(["make", "-B", "-C", str(AGENT_DIR), "asan"], capture_output=True, text=True)
    assert res.returncode == 0, f"make -C agent asan failed:\n{res.stdout}\n{res.stderr}"
    warnings = [ln for ln in (res.stdout + res.stderr).splitlines() if "warning" in ln.lower()]
    assert not warnings, warnings
    return AGENT_BIN


class Agent:
    def __init__(self, proc, port: int, truth: Path):
        self.proc = proc
        self.port = port
        self.truth_path = truth

    def truth(self) -> dict[str, float]:
        """The fake board's state: t (s), x, y (mm), theta (rad, not wrapped), vl, vr (units),
        el, er (pulses), mode."""
        for _ in range(200):
            try:
                text = self.truth_path.read_text()
            except FileNotFoundError:
                time.sleep(0.005)
                continue
            if text.endswith("\n"):
                return {k: float(v) for k, v in (kv.split("=") for kv in text.split())}
            time.sleep(0.005)
        raise AssertionError("no truth file")

    def tcp(self) -> "LineClient":
        return LineClient.tcp(self.port)

    @property
    def log(self) -> str:
        return "\n".join(self.proc.stderr_lines)

    def logged(self, *texts: str, timeout: float = 2.0) -> bool:
        """Whether every text shows in the agent's stderr within ``timeout`` (drained async)."""
        return bool(wait_for(lambda: all(t in self.log for t in texts), timeout))


@contextlib.contextmanager
def run_agent(agent_bin: Path, tmp_path: Path, *args: str, serial: str | None = None,
              env_extra: dict[str, str] | None = None) -> Iterator[Agent]:
    """A running agent on a free port (``--port 0``, read back from its ready line); stopped
    with SIGTERM afterwards, which must give exit code 0 and no sanitizer output."""
    world = tmp_path / "world.txt"
    world.write_text(WORLD)
    truth = tmp_path / f"truth-{time.monotonic_ns()}.txt"
    env = {**SANITIZER_ENV, "KH4FAKE_WORLD": str(world), "KH4FAKE_TRUTH": str(truth), **(env_extra or {})}
    cmd = [str(agent_bin), "--port", "0", *args]
    if serial is not None:
        cmd += ["--serial", serial]
    with managed_process(cmd, READY, timeout=20.0, env=env, term_timeout=5.0) as proc:
        agent = Agent(proc, int(proc.ready_match.group(3)), truth)
        yield agent
    err = "\n".join(proc.stderr_lines)
    assert "Sanitizer" not in err and "runtime error" not in err, err
    assert proc.returncode == 0, f"agent exit code {proc.returncode}\n{err}"


class LineClient:
    """A minimal client: one command line, one reply line; ``@`` lines are stream lines, kept in
    ``self.stream``. Replies end with CR LF (revision 2), or LF (``end=b"\\n"``, revision 1)."""

    def __init__(self, read, write, close):
        self._read, self._write, self._close = read, write, close
        self._buf = b""
        self.stream: list[bytes] = []
        self.end = b"\r\n"

    @classmethod
    def tcp(cls, port: int) -> "LineClient":
        s = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        c = cls(lambda: s.recv(65536), s.sendall, s.close)
        c.sock = s
        return c

    @classmethod
    def fd(cls, fd: int) -> "LineClient":
        def read() -> bytes:
            r, _, _ = select.select([fd], [], [], 5.0)
            if not r:
                raise TimeoutError("no reply on the pty")
            return os.read(fd, 65536)

        def write(data: bytes) -> None:
            while data:
                data = data[os.write(fd, data):]

        return cls(read, write, lambda: None)

    def send(self, data: bytes) -> None:
        self._write(data)

    def raw_line(self) -> bytes:
        """The next line, terminator included."""
        while b"\n" not in self._buf:
            chunk = self._read()
            if not chunk:
                raise ConnectionError("agent closed the link")
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return line + b"\n"

    def reply(self) -> str:
        """The next reply line (stream lines are set aside), without its CR LF."""
        while True:
            raw = self.raw_line()
            assert raw.endswith(self.end) and (self.end == b"\r\n" or not raw.endswith(b"\r\n")), raw
            if raw.startswith(b"@"):
                self.stream.append(raw[:-2])
                continue
            return raw[:-len(self.end)].decode("ascii")

    def cmd(self, line: str) -> str:
        self.send(line.encode("ascii") + b"\n")
        return self.reply()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._close()


@contextlib.contextmanager
def pty_link() -> Iterator[tuple[str, int]]:
    """A pty pair: the agent gets the slave's path (its "serial port"), the test the master."""
    master, slave = os.openpty()
    try:
        yield os.ttyname(slave), master
    finally:
        os.close(master)
        os.close(slave)


@contextlib.contextmanager
def link(agent_bin: Path, tmp_path: Path, transport: str, *args: str) -> Iterator[tuple[Agent, LineClient]]:
    """An agent and a client talking to it over ``transport`` ("tcp" or "serial")."""
    if transport == "tcp":
        with run_agent(agent_bin, tmp_path, *args) as agent:
            client = agent.tcp()
            try:
                yield agent, client
            finally:
                client.close()
    else:
        with pty_link() as (path, master), run_agent(agent_bin, tmp_path, *args, serial=path) as agent:
            yield agent, LineClient.fd(master)


def delta32(a: int, b: int) -> int:
    """b - a for signed 32-bit counters that wrap."""
    return (b - a + 2**31) % 2**32 - 2**31


def read_encoders(client: LineClient) -> tuple[int, int]:
    reply = client.cmd("R")
    m = re.fullmatch(r"r,(-?\d+),(-?\d+)", reply)
    assert m, reply
    return int(m.group(1)), int(m.group(2))


def drive_until(client: LineClient, left: int, right: int, done) -> None:
    """Send ``D,left,right`` at 50 Hz (the control rate) until ``done(encoders)``; then stop."""
    deadline = time.monotonic() + 20.0
    while True:
        assert client.cmd(f"D,{left},{right}") == "d"
        enc = read_encoders(client)
        if done(enc):
            break
        assert time.monotonic() < deadline, "the robot did not get there"
        time.sleep(0.02)
    assert client.cmd("D,0,0") == "d"


@pytest.mark.parametrize("transport", ["tcp", "serial"])
def test_straight_and_full_turn_match_the_board_truth(agent_bin, tmp_path, transport):
    """1 m straight, then a full turn on the spot: distance and heading computed from the
    agent's encoder replies are within 1 % of the fake board's truth. The encoders start near
    the 32-bit limit (set with Q), so the counters wrap during the run."""
    with link(agent_bin, tmp_path, transport) as (agent, c):
        assert c.cmd("Y").startswith("y,2,250,")
        assert c.cmd("C") == "c"
        assert c.cmd("Q,2147400000,-2147400000") == "q"
        e0 = read_encoders(c)
        t0 = agent.truth()
        target = 1000.0 / PULSE_MM  # pulses per wheel for 1 m
        drive_until(c, 1400, 1400, lambda e: (delta32(e0[0], e[0]) + delta32(e0[1], e[1])) / 2 >= target)
        time.sleep(0.05)
        e1 = read_encoders(c)
        t1 = agent.truth()
        dist_enc = (delta32(e0[0], e1[0]) + delta32(e0[1], e1[1])) / 2 * PULSE_MM
        dist_truth = math.hypot(t1["x"] - t0["x"], t1["y"] - t0["y"])
        assert dist_truth > 990.0
        assert abs(dist_enc - dist_truth) <= 0.01 * dist_truth, (dist_enc, dist_truth)
        assert e1[0] < 0 < e0[0], "the left counter wrapped past +2^31"

        full = 2 * math.pi * WHEEL_DISTANCE_MM / 2 / PULSE_MM  # pulses per wheel for one turn
        drive_until(c, -1000, 1000, lambda e: delta32(e1[1], e[1]) >= full)
        time.sleep(0.05)
        e2 = read_encoders(c)
        t2 = agent.truth()
        turn_enc = (delta32(e1[1], e2[1]) - delta32(e1[0], e2[0])) * PULSE_MM / WHEEL_DISTANCE_MM
        turn_truth = t2["theta"] - t1["theta"]
        assert turn_truth >= 2 * math.pi * 0.99
        assert abs(turn_enc - turn_truth) <= 0.01 * turn_truth, (turn_enc, turn_truth)
        assert math.hypot(t2["x"] - t1["x"], t2["y"] - t1["y"]) < 1.0  # turned on the spot
        assert t2["vl"] == 0 and t2["vr"] == 0


CONTROLLER = r"""
import socket, sys, time
s = socket.create_connection(("127.0.0.1", int(sys.argv[1])))
f = s.makefile("rwb", buffering=0)
def cmd(line):
    s.sendall(line + b"\n")
    return f.readline()
assert cmd(b"Y").startswith(b"y,2")
assert cmd(b"D,300,300") == b"d\r\n"
print("driving", flush=True)
while True:
    assert cmd(b"D,300,300") == b"d\r\n"
    time.sleep(0.02)
"""


def wait_wheels_zero(agent: Agent, timeout: float) -> float:
    """Seconds until the truth shows both wheels at zero (fails after ``timeout``)."""
    t0 = time.monotonic()
    while True:
        tr = agent.truth()
        if tr["vl"] == 0 and tr["vr"] == 0:
            return time.monotonic() - t0
        assert time.monotonic() - t0 < timeout, f"wheels still turning: {tr}\n{agent.log}"
        time.sleep(0.002)


@pytest.mark.serial
def test_deadman_when_the_controller_is_sigkilled(agent_bin, tmp_path):
    """A controller process driving at 50 Hz is SIGKILLed: the kernel closes its connection and
    the agent stops the wheels at once (rule 2); another connection sees zero speeds."""
    with run_agent(agent_bin, tmp_path) as agent:
        ctl = subprocess.Popen([sys.executable, "-c", CONTROLLER, str(agent.port)], stdout=subprocess.PIPE, text=True)
        try:
            assert ctl.stdout.readline().strip() == "driving"
            assert wait_for(lambda: agent.truth()["vl"] == 300, 2.0)
            time.sleep(0.2)
            assert agent.truth()["vl"] == 300  # still driving: the controller keeps sending
            ctl.send_signal(signal.SIGKILL)
            ctl.wait(5)
            elapsed = wait_wheels_zero(agent, 1.0)
        finally:
            if ctl.poll() is None:
                ctl.kill()
                ctl.wait(5)
            ctl.stdout.close()
        assert elapsed < 0.3, elapsed
        other = agent.tcp()
        try:
            assert other.cmd("E") == "e,0,0"
        finally:
            other.close()
        assert agent.logged("gone")


@pytest.mark.serial
@pytest.mark.parametrize("transport", ["tcp", "serial"])
def test_deadman_on_a_silent_link(agent_bin, tmp_path, transport):
    """The owner stops sending but keeps the link open: the wheels stop 250 ms after its last
    valid command (not before), read from the truth file and from another connection; an
    invalid line does not restart the timer; they stay stopped until the next D."""
    with link(agent_bin, tmp_path, transport) as (agent, c):
        assert c.cmd("Y").startswith("y,2,250")
        assert c.cmd("D,400,-400") == "d"
        t_last = time.monotonic()
        assert c.cmd("D,1") == "$,bad_args"  # not a valid command: no keep-alive
        wait_wheels_zero(agent, 1.0)
        since_last = time.monotonic() - t_last
        assert 0.2 <= since_last <= 0.4, since_last
        other = agent.tcp()
        try:
            assert other.cmd("E") == "e,0,0"
            time.sleep(0.3)
            assert other.cmd("E") == "e,0,0"  # stays stopped
        finally:
            other.close()
        assert c.cmd("D,100,100") == "d"  # the next D restarts the wheels
        assert wait_for(lambda: agent.truth()["vl"] == 100, 1.0)
        assert agent.logged("deadman")


@pytest.mark.serial
def test_reads_from_another_connection_do_not_keep_the_wheels_alive(agent_bin, tmp_path):
    """The deadman watches the OWNER: a reader polling at 50 Hz does not keep a silent owner's
    wheels turning."""
    with run_agent(agent_bin, tmp_path) as agent:
        owner, reader = agent.tcp(), agent.tcp()
        try:
            assert owner.cmd("D,300,300") == "d"
            t_last = time.monotonic()
            while agent.truth()["vl"] != 0:
                assert reader.cmd("E") in ("e,300,300", "e,0,0")
                assert reader.cmd("R").startswith("r,")
                assert time.monotonic() - t_last < 1.0, "the reader kept the wheels alive"
                time.sleep(0.02)
            assert 0.2 <= time.monotonic() - t_last <= 0.4
        finally:
            owner.close()
            reader.close()


@pytest.mark.serial
def test_deadman_time_is_configurable(agent_bin, tmp_path):
    with run_agent(agent_bin, tmp_path, "--deadman-ms", "100") as agent:
        c = agent.tcp()
        try:
            assert c.cmd("Y") == "y,2,100,0"
            assert c.cmd("D,200,200") == "d"
            t_last = time.monotonic()
            wait_wheels_zero(agent, 1.0)
            assert 0.08 <= time.monotonic() - t_last <= 0.25
        finally:
            c.close()


def test_one_controller_at_a_time_and_takeover(agent_bin, tmp_path):
    """INTERFACES.md section 1 on the agent: reads for all, D from a non-owner refused (nothing
    moves), C claims (wheels first to zero), an owner silent past the deadman lets the newcomer
    drive; a stock client (no Y) gets the bare `$`."""
    with run_agent(agent_bin, tmp_path) as agent:
        a, b, stock = agent.tcp(), agent.tcp(), agent.tcp()
        try:
            assert a.cmd("Y") == "y,2,250,0"
            assert b.cmd("Y") == "y,2,250,0"
            assert a.cmd("D,200,200") == "d"  # control was free: a owns it
            assert b.cmd("Y") == "y,2,250,-1"
            assert b.cmd("D,100,100") == "$,not_owner"
            assert b.cmd("I") == "$,not_owner"
            assert stock.cmd("D,100,100") == "$"
            assert b.cmd("E") == "e,200,200"  # reads are served to everyone
            assert agent.truth()["vl"] == 200
            assert a.cmd("D,200,200") == "d"
            # C: b claims at once, the wheels first go to zero
            assert b.cmd("C") == "c"
            tr = agent.truth()
            assert tr["vl"] == 0 and tr["vr"] == 0
            assert a.cmd("D,300,300") == "$,not_owner"
            assert b.cmd("Y") == "y,2,250,1"
            assert b.cmd("D,50,60") == "d"
            assert a.cmd("E") == "e,50,60"
            # b falls silent: after the deadman, a's D takes control back
            time.sleep(0.35)
            assert a.cmd("D,70,70") == "d"
            assert wait_for(lambda: agent.truth()["vl"] == 70, 1.0)
            assert b.cmd("D,10,10") == "$,not_owner"
            assert agent.logged("takes control", "claims control")
        finally:
            for c in (a, b, stock):
                c.close()
        # the owner's connection closing stopped the wheels
        wait_wheels_zero(agent, 1.0)


def fuzz_lines(n: int, seed: int, revision: int = 2) -> list[bytes]:
    """Random and malformed lines (no line terminators inside) that must not move the robot:
    valid D, Q, W and C commands are filtered out (revision 1: D, G and C)."""
    rng = random.Random(seed)
    letters = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdez$@,"
    templates = [
        b"D", b"D,", b"D,,", b"D,1", b"D,1,", b"D,1,2,3", b"D,x,1", b"D,1.5,2", b"D;1;1", b"D 1 1",
        b" D,1,1", b"D ,1,1", b"D,1,1 ", b"D,0x10,1", b"D,+-1,1", b"D,99999999999,1",
        b"D,2147483648,0", b"D,-2147483649,0", b"d,100,100", b"DD,1,1", b"D,1,,1", b"V", b"V,8",
        b"V,-1", b"W,2", b"W,1,5,5,5", b"W,1,10", b"Q,1", b"Q,a,b", b"I,1", b"E,0", b"R,1",
        b"\x00", b"D\x00,1,1", b"\xff\xfe", b"Z", b"X", b"A,1", b"K,1,2,3", b",", b"", b"1,2",
    ]
    valid = re.compile(rb"^(D,[+-]?\d{1,10},[+-]?\d{1,10}|Q,[+-]?\d{1,10},[+-]?\d{1,10}|W,[01](,\d+,\d+,\d+)?|C)$")
    if revision == 1:
        valid = re.compile(rb"^(D,[+-]?\d{1,10},[+-]?\d{1,10}|G,[+-]?\d{1,10},[+-]?\d{1,10}|C)$")
    out: list[bytes] = []
    while len(out) < n:
        kind = rng.random()
        if kind < 0.35:
            line = rng.choice(templates)
        elif kind < 0.6:
            line = bytes(rng.choice(letters) for _ in range(rng.randint(1, 12)))
        elif kind < 0.85:
            line = bytes(rng.choice([b for b in range(256) if b not in (10, 13)]) for _ in range(rng.randint(1, 40)))
        elif kind < 0.95:
            line = b"D," + b"9" * rng.randint(1, 300) + b",1"  # long numbers and long lines
        else:
            line = bytes(rng.choice(letters) for _ in range(rng.randint(128, 400)))
        if valid.match(line):
            continue
        out.append(line)
    return out


@pytest.mark.parametrize("transport,revision", [("tcp", 2), ("serial", 2), ("tcp", 1)])
def test_random_and_malformed_lines(agent_bin, tmp_path, transport, revision):
    """1,000 random and malformed lines: one reply per line, in order, errors as `$,reason`
    (revision 1: `z,reason`, LF endings), the agent stays up and nothing moves."""
    lines = fuzz_lines(1000, seed={("tcp", 2): 11, ("serial", 2): 12}.get((transport, revision), 13), revision=revision)
    with link(agent_bin, tmp_path, transport, *(["--protocol", "1"] if revision == 1 else [])) as (agent, c):
        if revision == 2:
            assert c.cmd("Y").startswith("y,2")
        else:
            c.end = b"\n"
        t0 = agent.truth()
        end = c.end
        error = re.compile(r"\$,(unknown_command|unsupported|bad_args|line_too_long|empty_line|not_owner)" if revision == 2
                           else r"z,(unknown_command|bad_args|line_too_long|not_owner)")
        replies: list[str] = []
        for k in range(0, len(lines), 50):  # pipelined in batches
            batch = lines[k:k + 50]
            c.send(b"".join(line + b"\n" for line in batch))
            for line in batch:
                raw = c.raw_line()
                assert raw.endswith(end) and (revision == 2 or not raw.endswith(b"\r\n")), (line, raw)
                assert not raw.startswith(b"@"), (line, raw)  # no W slipped through
                replies.append(raw[:-len(end)].decode("ascii"))
        assert len(replies) == len(lines)
        for line, reply in zip(lines, replies):
            if reply[:1] in ("$", "z") and error.fullmatch(reply):
                continue
            # a random line that happened to be a valid read (E, B, M, I, N, H ...)
            assert reply[0] == chr(line[0]).lower() and not reply.startswith(("$", "z,")), (line, reply)
        assert sum(r.endswith(",line_too_long") for r in replies) > 20
        assert agent.proc.poll() is None
        assert c.cmd("E") == "e,0,0"
        t1 = agent.truth()
        assert (t1["x"], t1["y"], t1["theta"]) == (t0["x"], t0["y"], t0["theta"])
        assert t1["vl"] == 0 and t1["vr"] == 0
        assert c.cmd("B") == ("b,E,2" if revision == 2 else "b,1,66")


def test_stock_kh4server_subset(agent_bin, tmp_path):
    """A stock kh4server client (no Y): K-Team's letters and reply formats, CR LF endings, the
    bare `$` error."""
    with run_agent(agent_bin, tmp_path) as agent:
        c = agent.tcp()
        try:
            c.send(b"B\r\n")
            assert c.raw_line() == b"b,E,2\r\n"
            assert c.cmd("I") == "i"
            assert c.cmd("R") == "r,0,0"
            assert c.cmd("D,100,-100") == "d"
            assert c.cmd("E") == "e,100,-100"
            time.sleep(0.1)
            left, right = read_encoders(c)
            assert left > 500 and right < -500 and abs(left + right) <= 1
            n = c.cmd("N").split(",")
            assert n[0] == "n" and len(n) == 13 and all(0 <= int(v) <= 1023 for v in n[1:])
            assert n[9:] == ["900"] * 4  # ground sensors from the world file
            g = c.cmd("G").split(",")
            assert g[0] == "g" and len(g) == 6
            assert c.cmd("V,0") == "v,7603"  # mV
            assert c.cmd("V,4") == "v,30.0"  # C
            assert c.cmd("V,5") == "v,87"  # %
            assert c.cmd("V,6") == "v,0"
            assert c.cmd("V") == "$"
            assert c.cmd("X") == "$"
            assert c.cmd("D,1") == "$"
            assert c.cmd("M") == "m"  # motors idle
            assert c.cmd("E") == "e,0,0"
            assert agent.truth()["mode"] == 0
            assert c.cmd("D,50,50") == "d"  # D sets speed mode again, as kh4server does
            assert wait_for(lambda: agent.truth()["vl"] == 50, 1.0)
        finally:
            c.close()


def test_revision1_mode(agent_bin, tmp_path):
    """`--protocol 1`: revision 1 (docs/agent-protocol.md) for the controllers written for it:
    `H` encoders, `G,l,r` sets them, `N` 8 values, `V` one reply, `B` `b,1,firmware`, `z,reason`
    errors, LF endings, a lone CR is part of the line; one owner (`D` refused with
    `z,not_owner`, `C` claims); the deadman: wheels stopped 250 ms after the owner's last valid
    command."""
    with run_agent(agent_bin, tmp_path, "--protocol", "1") as agent:
        assert agent.proc.ready_match.group(1) == "1"
        c, other = agent.tcp(), agent.tcp()
        c.end = other.end = b"\n"
        try:
            assert c.cmd("Y") == "z,unknown_command"  # what the backend's detection relies on
            assert c.cmd("B") == "b,1,66"
            assert c.cmd("G,1000,-1000") == "g"
            assert c.cmd("H") == "h,1000,-1000"
            assert c.cmd("D,100,-100") == "d"
            assert other.cmd("E") == "e,100,-100"  # reads are served to everyone
            assert other.cmd("D,5,5") == "z,not_owner" and agent.truth()["vl"] == 100
            time.sleep(0.05)
            left, right = (int(v) for v in c.cmd("H").split(",")[1:])
            assert left > 1400 and right < -1400
            ir = c.cmd("N").split(",")
            assert ir[0] == "n" and len(ir) == 9 and int(ir[4]) > 50  # the post ahead, front sensor
            assert c.cmd("V") == "v,7603,87,0"
            for line, reason in (("R", "unknown_command"), ("W,1", "unknown_command"), ("Q,0,0", "unknown_command"),
                                 ("d,1,1", "unknown_command"), ("D,1", "bad_args"), ("V,0", "bad_args"), ("", "bad_args"),
                                 ("E" * 128, "line_too_long")):
                assert c.cmd(line) == f"z,{reason}", line
            c.send(b"E\rE\nE\r\n")  # LF ends a line, a CR before it is dropped, a lone CR is not an ending
            assert [c.reply(), c.reply()] == ["z,bad_args", "e,100,-100"]
            t_last = time.monotonic()
            wait_wheels_zero(agent, 1.0)  # the owner falls silent
            assert 0.2 <= time.monotonic() - t_last <= 0.4
            assert other.cmd("C") == "c"
            assert c.cmd("D,100,100") == "z,not_owner"
            assert other.cmd("D,50,50") == "d" and agent.truth()["vl"] == 50
        finally:
            c.close()
            other.close()
        wait_wheels_zero(agent, 1.0)  # the owner's connection closed


def test_sensors_follow_the_world_file(agent_bin, tmp_path):
    """IR and ultrasonic from the world: the post 100 mm ahead of the front sensor's rim, the
    wall 400 mm to the left."""
    with run_agent(agent_bin, tmp_path) as agent:
        c = agent.tcp()
        try:
            ir = [int(v) for v in c.cmd("N").split(",")[1:]]
            assert ir[3] > 50 and ir[3] == max(ir[:8])  # front: the post at 170 - 30 - 70.4 mm
            assert ir[1] == 0  # left: the wall is out of IR range
            us = [int(v) for v in c.cmd("G").split(",")[1:]]
            assert us[0] == 33  # left 90 degrees: 400 - 70.4 mm = 33 cm
            assert us[2] == 0  # front: the post is nearer than 25 cm
            assert us[3] == 1000 and us[4] == 1000  # right: nothing in range
        finally:
            c.close()


@pytest.mark.serial
def test_streaming_mode(agent_bin, tmp_path):
    """W,1: odometry at 100 Hz, IR at 50 Hz, ultrasonic at 10 Hz as `@` lines, interleaved with
    replies that still come one per command; W,0 stops them."""
    with run_agent(agent_bin, tmp_path) as agent:
        c = agent.tcp()
        try:
            assert c.cmd("Y").startswith("y,2")
            assert c.cmd("W,1") == "w,10,20,100"
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.0:
                assert c.cmd("D,200,200") == "d"
                time.sleep(0.02)
            assert c.cmd("W,0") == "w,0,0,0"
            odo = [s.decode().split(",") for s in c.stream if s.startswith(b"@o,")]
            ir = [s.decode().split(",") for s in c.stream if s.startswith(b"@n,")]
            us = [s.decode().split(",") for s in c.stream if s.startswith(b"@g,")]
            # about 100, 50 and 10 lines in the second; lower bounds loose for a loaded machine
            # (a line more than half a period late restarts the schedule, no burst)
            assert 50 <= len(odo) <= 112, len(odo)
            assert 25 <= len(ir) <= 57, len(ir)
            assert 5 <= len(us) <= 12, len(us)
            assert all(len(o) == 6 for o in odo) and all(len(v) == 14 for v in ir) and all(len(v) == 7 for v in us)
            stamps = [int(o[1]) for o in odo]
            assert stamps == sorted(stamps)
            gaps = sorted(b - a for a, b in zip(stamps, stamps[1:]))
            assert 9 <= gaps[len(gaps) // 2] <= 11, gaps  # the agent's clock: 10 ms apart
            assert gaps[0] >= 5, gaps  # never closer than half a period
            lefts = [int(o[2]) for o in odo]
            assert lefts == sorted(lefts) and lefts[-1] > lefts[0]
            assert odo[-1][4:] == ["200", "200"]
            c.stream.clear()
            time.sleep(0.1)
            assert c.cmd("E") == "e,200,200"
            assert not c.stream  # stopped
            assert c.cmd("W,1,5,0,0") == "$,bad_args"  # below 10 ms
            assert c.cmd("W,1,50,0,0") == "w,50,0,0"
        finally:
            c.close()


def test_long_lines_and_terminators(agent_bin, tmp_path):
    with run_agent(agent_bin, tmp_path) as agent:
        c = agent.tcp()
        try:
            assert c.cmd("Y").startswith("y,2")
            assert c.cmd("E" * 127) == "$,bad_args"  # 127 bytes + LF = the limit
            assert c.cmd("E" * 128) == "$,line_too_long"
            assert c.cmd("D," + "1" * 500 + ",1") == "$,line_too_long"
            c.send(b"E\rE\r\nE\n\r\n")  # CR, CR LF and LF all end a line; the last is empty
            assert [c.reply() for _ in range(4)] == ["e,0,0", "e,0,0", "e,0,0", "$,empty_line"]
            assert c.cmd("E") == "e,0,0"
        finally:
            c.close()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_stops_the_wheels_and_idles_the_motors(agent_bin, tmp_path, sig):
    with run_agent(agent_bin, tmp_path) as agent:
        c = agent.tcp()
        try:
            assert c.cmd("D,500,500") == "d"
            assert agent.truth()["vl"] == 500
            agent.proc.send_signal(sig)
            assert agent.proc.wait(5) == 0
        finally:
            c.close()
        tr = agent.truth()
        assert tr["vl"] == 0 and tr["vr"] == 0 and tr["mode"] == 0
        assert agent.logged("wheels zero, motors idle")


def test_bad_options_are_refused(agent_bin):
    for args in (["--port", "x"], ["--deadman-ms", "5"], ["--baud", "1234"], ["--no-tcp"], ["--frobnicate"],
                 ["--protocol", "3"], ["--protocol", "rev1"]):
        res = subprocess.run([str(agent_bin), *args], capture_output=True, text=True, timeout=10,
                             env={**os.environ, **SANITIZER_ENV})
        assert res.returncode == 2, (args, res.stderr)
        assert "khepera-agent:" in res.stderr and "Sanitizer" not in res.stderr


@pytest.mark.serial
def test_serial_hangup_stops_the_wheels(agent_bin, tmp_path):
    """The serial controller's end goes away (the pty master closes): rule 2, the wheels stop
    at once and control is free."""
    master, slave = os.openpty()
    try:
        with run_agent(agent_bin, tmp_path, "--no-tcp", serial=os.ttyname(slave)) as agent:
            c = LineClient.fd(master)
            assert c.cmd("D,300,300") == "d"
            assert agent.truth()["vl"] == 300
            os.close(master)
            master = -1
            elapsed = wait_wheels_zero(agent, 1.0)
            assert elapsed < 0.1, elapsed
            assert agent.logged("gone")
    finally:
        if master >= 0:
            os.close(master)
        os.close(slave)


def test_board_errors_are_answered_not_fatal(agent_bin, tmp_path):
    """A failing libkhepera call gives `$,hw_error` (bare `$` for a stock client); the agent
    keeps serving, and the motors still answer."""
    with run_agent(agent_bin, tmp_path, env_extra={"KH4FAKE_FAIL": "sensors"}) as agent:
        c = agent.tcp()
        try:
            assert c.cmd("N") == "$"
            assert c.cmd("Y").startswith("y,2")
            for line in ("N", "G", "V,0", "B"):
                assert c.cmd(line) == "$,hw_error", line
            assert c.cmd("D,100,100") == "d"
            assert c.cmd("E") == "e,100,100"
            assert agent.logged("board call failed")
        finally:
            c.close()


def test_connections_beyond_the_limit_are_closed(agent_bin, tmp_path):
    """At most 8 connections; a 9th is closed at once, the others keep working."""
    with run_agent(agent_bin, tmp_path) as agent:
        clients = [agent.tcp() for _ in range(8)]
        try:
            for c in clients:
                assert c.cmd("E") == "e,0,0"
            extra = agent.tcp()
            try:
                extra.send(b"E\n")
                with pytest.raises((ConnectionError, OSError)):
                    extra.reply()
            finally:
                extra.close()
            assert clients[0].cmd("E") == "e,0,0"
        finally:
            for c in clients:
                c.close()
