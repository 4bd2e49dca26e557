"""A fake Khepera IV agent for tests: an ideal robot behind the simulator's protocol code.

The robot side of the protocol (replies, ownership, deadman, hello, fault injection) is
:mod:`sim_robot.protocol_server` (``Session``, ``answer``, ``Faults``): the one implementation
the simulator serves too. This module only adds an ideal board (the wheels take the commanded
speed at once, the encoder counters integrate it in real time, 1 speed unit = 1 pulse per
10 ms; the pose is integrated exactly as well, for a ground truth) and three ways to reach it:
a real TCP socket, a pty (the serial path) and memory (:meth:`FakeAgent.memory_transport`, a
:class:`hal.transport.MemoryTransport`; with ``clock``, a :class:`nav.clock.ManualClock`, the
robot moves only when the clock does, and a memory connection's deadman is checked when it next
speaks). ``dialect="kh4server"`` serves K-Team's stock server (no deadman, no ownership),
``dialect="rev1"`` revision 1 (``H``, ``G,l,r``, 8 IR values, ``z,...`` errors, LF endings).

Misbehaviour: ``drop()`` the connections, ``stop()`` listening and ``start()`` again on the
same port, ``inject("noise" | "wrong_letter" | "nonint" | "oversized" | "silent_once" | "drop",
n)``, ``silent = True`` (reads, never answers), ``faults.delay_s`` (slow replies).
"""

from __future__ import annotations

import os
import select
import socket
import threading
import time
import tty

from hal.protocol import (
    DEADMAN_DIALECTS,
    DEADMAN_S,
    PULSE_TO_MM,
    SPEED_UNIT_MM_S,
    LineAssembler,
    units_to_mm_s,
    wrap_int32,
)
from nav.kinematics import integrate_pose
from sim_robot.protocol_server import Faults, Session
from sim_robot.sim import Arbiter

#: pulses per second for one speed unit (0.6781 mm/s / 0.006781 mm = 100)
PULSES_PER_S_PER_UNIT = SPEED_UNIT_MM_S / PULSE_TO_MM


class FakeAgent:
    def __init__(self, deadman_s: float = DEADMAN_S, wheel_distance_mm: float = 105.4,
                 firmware: int = 0x42, start_counts: tuple[int, int] = (0, 0), clock=None,
                 dialect: str = "agent") -> None:
        self._now = clock.monotonic if clock is not None else time.monotonic
        self.dialect = dialect
        self.faults = Faults()
        self.arbiter = Arbiter(deadman_s)
        #: ``V,k`` values: 7600 mV, 87 %, charger plugged
        self.battery = {0: 7600, 1: -300, 2: -290, 3: 1100, 4: 30.5, 5: 87, 6: 1, 7: 0}
        self._ids = 0
        self.memory_up = True
        self._memory_conns: list[_MemoryConnection] = []
        self.deadman_s = deadman_s
        self.wheel_distance_mm = wheel_distance_mm
        self.firmware = firmware
        self._lock = threading.RLock()
        self._t = self._now()
        self._units = (0, 0)
        self._enc = [float(start_counts[0]), float(start_counts[1])]
        self.pose = (0.0, 0.0, 0.0)
        self.commands: list[tuple[float, str, tuple[int, ...]]] = []
        self.deadman_trips = 0
        self.connections = 0
        self.port: int | None = None
        self._listener: socket.socket | None = None
        self._conns: list[socket.socket] = []
        self.refused = 0
        self._threads: list[threading.Thread] = []
        self._closed = threading.Event()
        self._pty: tuple[int, int] | None = None
        self._accept_thread: threading.Thread | None = None
        self.pty_path: str | None = None

    # -- the ideal robot -------------------------------------------------------------------
    def _advance(self, now: float | None = None) -> None:
        now = self._now() if now is None else now
        with self._lock:
            dt = now - self._t
            self._t = now
            if dt <= 0:
                return
            ul, ur = self._units
            self._enc[0] += ul * PULSES_PER_S_PER_UNIT * dt
            self._enc[1] += ur * PULSES_PER_S_PER_UNIT * dt
            x, y, th = self.pose
            self.pose = integrate_pose(x, y, th, units_to_mm_s(ul), units_to_mm_s(ur), self.wheel_distance_mm, dt)

    def set_units(self, left: int, right: int) -> None:
        with self._lock:
            self._advance()
            self._units = (left, right)

    # the board interface of sim_robot.protocol_server.answer
    def set_speed_units(self, left: int, right: int, now: float | None = None) -> None:
        self.set_units(left, right)

    def wheel_speed_units(self) -> tuple[int, int]:
        return self.units

    def set_encoders(self, left: int, right: int) -> None:
        with self._lock:
            self._advance()
            self._enc = [float(left), float(right)]

    def proximity(self) -> list[int]:
        """8 ring values then 4 ground values."""
        return [10, 20, 30, 1000, 40, 50, 60, 70, 900, 910, 920, 930]

    def ultrasonic(self) -> list[float | None]:
        """5 ranges (mm): something 330 mm ahead on the left 90 degrees, nothing elsewhere."""
        return [330.0, None, None, None, None]

    @property
    def silent(self) -> bool:
        return self.faults.silent

    @silent.setter
    def silent(self, value: bool) -> None:
        self.faults.silent = bool(value)

    @property
    def owner(self) -> str | None:
        return self.arbiter.owner()

    @property
    def units(self) -> tuple[int, int]:
        with self._lock:
            return self._units

    def encoders(self) -> tuple[int, int]:
        with self._lock:
            self._advance()
            return wrap_int32(round(self._enc[0])), wrap_int32(round(self._enc[1]))

    def truth(self) -> tuple[float, float, float]:
        with self._lock:
            self._advance()
            return self.pose

    def distance_mm(self) -> tuple[float, float]:
        """Distance each wheel travelled since the start (from the exact counters)."""
        with self._lock:
            self._advance()
            return self._enc[0] * PULSE_TO_MM, self._enc[1] * PULSE_TO_MM

    # -- fault injection -------------------------------------------------------------------
    def inject(self, kind: str, count: int = 1) -> None:
        self.faults.inject(kind, count)

    def drop(self) -> None:
        """Close every open connection (as if the link broke); keep listening."""
        with self._lock:
            conns, self._conns = self._conns, []
            memory, self._memory_conns = self._memory_conns, []
        for m in memory:
            m.dropped = True
        for c in conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    # -- TCP -------------------------------------------------------------------------------
    def start(self, host: str = "127.0.0.1", port: int | None = None) -> "FakeAgent":
        """Listen (again) on ``port`` (default: the previous one, or a free port)."""
        self._closed.clear()
        port = self.port if port is None and self.port is not None else (port or 0)
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(4)
        sock.settimeout(0.05)
        self._listener = sock
        self.port = sock.getsockname()[1]
        t = threading.Thread(target=self._accept_loop, args=(sock,), daemon=True)
        t.start()
        self._accept_thread = t
        self._threads.append(t)
        return self

    def stop(self) -> None:
        """Stop listening and drop the connections (the agent is gone)."""
        sock, self._listener = self._listener, None
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)  # wakes the accept() of the accept thread
            except OSError:
                pass
            if self._accept_thread is not None:
                self._accept_thread.join(timeout=1.0)
            sock.close()
        self.drop()

    def _accept_loop(self, sock: socket.socket) -> None:
        while self._listener is sock:
            try:
                conn, _ = sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:  # several connections; the owner rule decides who drives
                self._conns.append(conn)
                self.connections += 1
            t = threading.Thread(target=self._serve_socket, args=(conn,), daemon=True)
            t.start()
            self._threads.append(t)

    def _serve_socket(self, conn: socket.socket) -> None:
        conn.settimeout(1.0)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # as the agent: no Nagle delay
        try:
            self._serve(conn.fileno(), conn.recv, conn.sendall, lambda: conn in self._conns_snapshot())
        finally:
            with self._lock:
                if conn in self._conns:
                    self._conns.remove(conn)
            conn.close()

    def _conns_snapshot(self) -> list[socket.socket]:
        with self._lock:
            return list(self._conns)

    # -- pty (the serial path) -------------------------------------------------------------
    def open_pty(self) -> str:
        """Serve on a pseudo-terminal; returns the slave device path for pyserial."""
        master, slave = os.openpty()
        tty.setraw(slave)
        tty.setraw(master)
        self._pty = (master, slave)
        self.pty_path = os.ttyname(slave)

        def write_all(data: bytes) -> None:
            while data:
                n = os.write(master, data)
                data = data[n:]

        def read(n: int) -> bytes | None:
            try:
                return os.read(master, n)
            except OSError:  # EIO while no one has the slave open: nothing to read
                time.sleep(0.01)
                return None

        t = threading.Thread(target=self._serve, args=(master, read, write_all, lambda: self._pty is not None),
                             daemon=True)
        t.start()
        self._threads.append(t)
        return self.pty_path

    # -- the protocol loop -----------------------------------------------------------------
    def session(self) -> Session:
        """The protocol state of a new connection (the simulator's protocol code)."""
        with self._lock:
            self._ids += 1
            ident = f"fake#{self._ids}"

        def refused() -> None:
            self.refused += 1

        return Session(self, ident, dialect=self.dialect, arbiter=self.arbiter, stop=lambda: self.set_units(0, 0),
                       clock=self._now, faults=self.faults, battery=self.battery, on_refused=refused)

    def handle(self, session: Session, item) -> tuple[bytes | None, bool, str | None]:
        """One line through ``session``; records the parsed command in ``commands``."""
        if isinstance(item, bytes):
            from hal.protocol import ProtocolError, parse_command

            try:
                letter, args = parse_command(item, self.dialect)
                with self._lock:
                    self.commands.append((self._now(), letter, args))
            except ProtocolError:
                pass
        reply, valid, fault = session.handle_line(item)
        if valid and self.dialect in DEADMAN_DIALECTS:
            self.arbiter.touch(session.ident, self._now())
        return reply, valid, fault

    def _check_deadman(self, session: Session, last_cmd: float | None) -> float | None:
        if self.dialect in DEADMAN_DIALECTS and last_cmd is not None and self._now() - last_cmd > self.deadman_s:
            if self.arbiter.is_owner(session.ident) or self.arbiter.owner() is None:
                self.deadman_trips += 1
                self.set_units(0, 0)
            return None
        return last_cmd

    def _serve(self, fd: int, recv, send, alive) -> None:
        session = self.session()
        lines = LineAssembler(cr_ends=self.dialect != "rev1")
        last_cmd: float | None = None
        while alive() and not self._closed.is_set():
            try:
                readable, _, _ = select.select([fd], [], [], 0.01)
            except (OSError, ValueError):
                break
            if readable:
                try:
                    data = recv(4096)
                except OSError:
                    break
                if data is None:
                    continue
                if not data:
                    if self._pty is not None and fd == self._pty[0]:
                        continue
                    break
                dropped = False
                for item in lines.feed(data):
                    reply, valid, fault = self.handle(session, item)
                    if fault == "drop":
                        dropped = True
                        break
                    if valid:
                        last_cmd = self._now()
                    if reply is not None:
                        delay = self.faults.delay_s
                        if delay > 0:
                            time.sleep(delay)
                        try:
                            send(reply)
                        except OSError:
                            dropped = True
                            break
                if dropped:
                    break
                stream = session.stream_due(self._now())
                if stream:
                    try:
                        send(stream)
                    except OSError:
                        break
            else:
                stream = session.stream_due(self._now())
                if stream:
                    try:
                        send(stream)
                    except OSError:
                        break
            last_cmd = self._check_deadman(session, last_cmd)
        self._release(session.ident)

    # -- in memory (hal.transport.MemoryTransport) ---------------------------------------------
    def memory_transport(self, timeout_s: float = 0.2):
        """A :class:`hal.transport.MemoryTransport` to this agent (each ``open()`` is a new
        connection, refused while ``memory_up`` is False)."""
        from hal.transport import MemoryTransport

        def connect():
            if not self.memory_up:
                raise ConnectionRefusedError("fake agent: not accepting (memory_up = False)")
            conn = _MemoryConnection(self)
            with self._lock:
                self._memory_conns.append(conn)
                self.connections += 1
            return conn

        return MemoryTransport(connect, timeout_s=timeout_s, name="fake-agent")

    def _release(self, ident: str) -> None:
        """A connection closed: stop the wheels if it owned them (or nobody did); the stock
        server keeps them turning."""
        if self.dialect not in DEADMAN_DIALECTS:
            return
        owner = self.arbiter.owner()
        if self.arbiter.release(ident) or owner is None:
            self.set_units(0, 0)

    def speed_commands(self) -> list[tuple[float, tuple[int, ...]]]:
        with self._lock:
            return [(t, a) for t, letter, a in self.commands if letter == "D"]

    def close(self) -> None:
        self._closed.set()
        self.stop()
        pty, self._pty = self._pty, None
        for t in self._threads:
            t.join(timeout=1.0)
        if pty is not None:
            for fd in pty:
                try:
                    os.close(fd)
                except OSError:
                    pass

    def __enter__(self) -> "FakeAgent":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _MemoryConnection:
    """The agent's side of one in-memory connection: request bytes in, reply bytes out."""

    def __init__(self, agent: FakeAgent) -> None:
        self.agent = agent
        self.session = agent.session()
        self.lines = LineAssembler(cr_ends=agent.dialect != "rev1")
        self.dropped = False
        self.closed = False
        self.last_cmd: float | None = None

    def __call__(self, data: bytes) -> bytes | None:
        agent = self.agent
        if self.dropped or self.closed:
            raise ConnectionResetError("fake agent: connection dropped")
        self.last_cmd = agent._check_deadman(self.session, self.last_cmd)
        replies = []
        for item in self.lines.feed(data):
            reply, valid, fault = agent.handle(self.session, item)
            if fault == "drop":
                self.dropped = True
                raise ConnectionResetError("fake agent: fault injected: drop")
            if valid:
                self.last_cmd = agent._now()
            if reply is not None:
                replies.append(reply)
        return b"".join(replies) or None

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        with self.agent._lock:
            if self in self.agent._memory_conns:
                self.agent._memory_conns.remove(self)
        self.agent._release(self.session.ident)
