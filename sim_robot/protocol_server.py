"""The Khepera IV line protocol served over TCP for the simulator, in its three dialects.

``python -m sim_robot --protocol-port PORT`` starts this next to the Zenoh interface, so the
real robot's backend (``hal.khepera4``) is tested end to end against the simulated robot.
``--protocol agent`` (default) serves revision 2, the protocol of our C agent
(docs/agent-protocol.md); ``--protocol kh4server`` serves K-Team's stock kh4server: the stock
letters only, every error ``$``, **no deadman and no ownership**, as the real one;
``--protocol rev1`` serves revision 1, our first protocol (``H`` encoders, ``G,l,r`` sets them,
8 IR values, ``z,<reason>`` errors, ``\\n`` endings; ownership, the deadman, no streaming), for
the controllers written for it. Parsing and encoding come from :mod:`hal.protocol` (the same
code the backend uses).

One implementation of the robot side of the protocol for the simulator and the tests:
:func:`answer` turns one parsed command into its reply for any *board* (the simulator, or the
tests' ideal robot in ``tests/support/fake_agent.py``), :class:`Faults` injects faults (garbled, wrong
letter, non-integer, oversized replies, silence, slow replies, dropped connections), and
:class:`Session` keeps one connection's state (hello, streaming) and applies the ownership and
deadman rules through an arbiter.

Behaviour of the real agent it reproduces (revision 2):

- one controller at a time, the CONNECTION being the controller's identity: reads are served to
  every connection; ``D``, ``I``, ``Q``, ``M`` from a connection that is not the owner get
  ``$`` (``$,not_owner`` after ``Y``) and move nothing, unless the owner has been silent for
  more than ``deadman_s`` (then the sender becomes the owner, logged at WARNING); ``C`` makes
  the sender the owner at once (wheels first set to 0). The owner is shared with the Zenoh side
  (``arbiter``: :class:`sim_robot.sim.Arbiter`);
- the deadman rule: no valid command from the owner for ``deadman_s`` (250 ms) -> wheels
  stopped; the owner's connection closed -> wheels stopped and ownership freed;
- ``W`` streaming (``@o`` odometry, ``@n`` IR, ``@g`` ultrasonic at the periods asked);
- speeds clamped to +-``MAX_SPEED_UNITS``, 32-bit wrapping encoder counters, ``$`` errors
  (``$,<reason>`` after ``Y``), lines longer than ``MAX_LINE`` refused.

Revision 1 differs as docs/agent-protocol.md, "Revision 1", says: only ``D`` needs the
ownership (``z,not_owner``), ``C`` claims, a line ends with ``\\n`` only.

The simulator (thread-safe) is used through ``set_speed_units(l, r, now)``,
``wheel_speed_units()``, ``encoders()``, ``set_encoders(l, r)``, ``proximity()`` (8 ring values)
and ``ultrasonic()`` (5 ranges, mm or None).
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from typing import Any, Callable

from hal.protocol import (
    DEADMAN_DIALECTS,
    DEADMAN_S,
    DIALECTS,
    IR_GROUND_COUNT,
    IR_MAX,
    IR_RING_COUNT,
    MAX_SPEED_UNITS,
    NOT_OWNER,
    PROTOCOL_VERSION,
    REV1_VERSION,
    LineAssembler,
    ProtocolError,
    encode_error,
    encode_reply,
    encode_stream,
    error_reason,
    ir_values,
    parse_command,
    us_values,
    wrap_int32,
)

__all__ = ["FAULT_KINDS", "MAX_CLIENTS", "Faults", "ProtocolServer", "Session", "answer", "serve_in_thread"]

log = logging.getLogger(__name__)

#: firmware byte of the ``b`` reply of the simulator (``b,E,2``, as a Khepera IV board)
SIM_FIRMWARE = 0x42
#: the ground IR sensors of the simulator see a plain grey floor
SIM_GROUND = 900
#: the commands that change the robot: owner only (revision 2; revision 1: ``D`` only)
OWNER_LETTERS = frozenset("DIQM")
REV1_OWNER_LETTERS = frozenset("D")
#: faults :meth:`Faults.inject` knows
FAULT_KINDS = ("noise", "wrong_letter", "nonint", "oversized", "silent_once", "drop")


def us_cm(ranges_mm) -> tuple[int, ...]:
    """Simulated ultrasonic ranges (mm or None) to the agent's ``G`` values (cm): 0 when
    nearer than 25 cm, 1000 when nothing within 250 cm."""
    out = []
    for r in ranges_mm:
        if r is None or r > 2500:
            out.append(1000)
        elif r < 250:
            out.append(0)
        else:
            out.append(int(round(r / 10.0)))
    return us_values(out)


def answer(board: Any, letter: str, args: tuple[int, ...], *, now: float, dialect: str = "agent",
           battery: dict[int, int | float] | None = None) -> bytes:
    """The reply to one parsed, permitted command for ``board`` (``kh4_*`` call of the real
    agent in brackets). ``board`` has ``set_speed_units(l, r, now)``, ``wheel_speed_units()``,
    ``encoders()``, ``set_encoders(l, r)``, ``proximity()`` (8 or 12 values), ``ultrasonic()``
    (5 mm ranges or None) and optionally ``firmware`` (byte). Raises on a board failure."""
    if dialect == "rev1":
        return _answer_rev1(board, letter, args, now=now, battery=battery)
    if letter == "D":  # kh4_set_speed
        lo, hi = -MAX_SPEED_UNITS, MAX_SPEED_UNITS
        board.set_speed_units(max(lo, min(hi, args[0])), max(lo, min(hi, args[1])), now)
        return encode_reply("d")
    if letter == "E":  # kh4_get_speed
        el, er = board.wheel_speed_units()
        return encode_reply("e", int(el), int(er))
    if letter == "R":  # kh4_get_position
        left, right = board.encoders()
        return encode_reply("r", wrap_int32(int(left)), wrap_int32(int(right)))
    if letter in ("I", "Q"):  # kh4_ResetEncoders (+ an offset for Q)
        board.set_encoders(*(args if letter == "Q" else (0, 0)))
        return encode_reply(letter.lower())
    if letter == "M":  # stop, kh4RegIdle
        board.set_speed_units(0, 0, now)
        return encode_reply("m")
    if letter == "N":  # kh4_proximity_ir: 8 ring + 4 ground
        values = list(board.proximity())
        if len(values) == 8:
            values += [SIM_GROUND] * IR_GROUND_COUNT
        return encode_reply("n", *ir_values(values))
    if letter == "G":  # kh4_measure_us, cm
        return encode_reply("g", *us_cm(board.ultrasonic()))
    if letter == "V":  # kh4_battery_status
        k = args[0]
        if not 0 <= k <= 7:
            raise ProtocolError("V,k: k must be 0..7")
        value = (battery or DEFAULT_BATTERY).get(k, 0)
        if k == 4:  # temperature, one decimal (the one non-integer reply)
            return f"v,{float(value):.1f}\r\n".encode("ascii")
        return encode_reply("v", int(value))
    if letter == "B":  # kh4_revision
        return encode_reply("b", int(getattr(board, "firmware", SIM_FIRMWARE)))
    if letter == "C":
        return encode_reply("c")
    raise ProtocolError(f"no reply for {letter}")  # pragma: no cover - callers filter


def _answer_rev1(board: Any, letter: str, args: tuple[int, ...], *, now: float,
                 battery: dict[int, int | float] | None) -> bytes:
    """Revision 1's replies (``\\n`` endings): ``H`` encoders, ``G,l,r`` sets them, ``N`` the 8
    ring values, ``V`` -> ``v,mV,percent,charging``, ``B`` -> ``b,1,firmware``."""
    if letter == "D":
        lo, hi = -MAX_SPEED_UNITS, MAX_SPEED_UNITS
        board.set_speed_units(max(lo, min(hi, args[0])), max(lo, min(hi, args[1])), now)
        return encode_reply("d", dialect="rev1")
    if letter == "E":
        el, er = board.wheel_speed_units()
        return encode_reply("e", int(el), int(er), dialect="rev1")
    if letter == "H":
        left, right = board.encoders()
        return encode_reply("h", wrap_int32(int(left)), wrap_int32(int(right)), dialect="rev1")
    if letter == "G":
        board.set_encoders(args[0], args[1])
        return encode_reply("g", dialect="rev1")
    if letter == "N":
        ring = list(board.proximity())[:IR_RING_COUNT]  # the ring only: revision 1 has no ground values
        return encode_reply("n", *(max(0, min(IR_MAX, int(v))) for v in ring), dialect="rev1")
    if letter == "V":
        b = battery or DEFAULT_BATTERY
        return encode_reply("v", int(b.get(0, 0)), int(b.get(5, 0)), int(b.get(6, 0)), dialect="rev1")
    if letter == "B":
        return encode_reply("b", REV1_VERSION, int(getattr(board, "firmware", SIM_FIRMWARE)), dialect="rev1")
    if letter == "C":
        return encode_reply("c", dialect="rev1")
    raise ProtocolError(f"no reply for {letter}")  # pragma: no cover - callers filter


#: ``V,k`` values of a healthy battery: voltage mV, current mA, average mA, capacity mAh,
#: temperature C, percent, charger plugged, status
DEFAULT_BATTERY: dict[int, int | float] = {0: 7400, 1: -350, 2: -340, 3: 1200, 4: 31.5, 5: 87, 6: 0, 7: 0}


class Faults:
    """Fault injection for a robot-side server (tests): ``inject(kind, n)`` spoils the next
    ``n`` replies: ``noise`` (garbage bytes), ``wrong_letter``, ``nonint``, ``oversized``,
    ``silent_once`` (no reply), ``drop`` (the connection is closed instead of answering);
    ``silent = True`` answers nothing until reset; ``delay_s`` delays every reply."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._queue: list[str] = []
        self.silent = False
        self.delay_s = 0.0

    def inject(self, kind: str, count: int = 1) -> None:
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {kind!r} (one of {', '.join(FAULT_KINDS)})")
        with self._lock:
            self._queue.extend([kind] * int(count))

    def clear(self) -> None:
        with self._lock:
            self._queue.clear()
        self.silent = False
        self.delay_s = 0.0

    def next(self) -> str | None:
        with self._lock:
            return self._queue.pop(0) if self._queue else None

    @staticmethod
    def spoil(kind: str | None, reply: bytes) -> bytes | None:
        """The reply as the fault makes it (None: no reply)."""
        if kind is None:
            return reply
        if kind == "noise":
            return b"\x00\xff#garbage!\r\n"
        if kind == "wrong_letter":
            return b"q,1,2\r\n" if reply[:1] != b"q" else b"k,1\r\n"
        if kind == "nonint":
            return reply[:1] + b",1.5,x\r\n"
        if kind == "oversized":
            return b"r," + b"1" * 300 + b"\r\n"
        if kind == "silent_once":
            return None
        return reply


class Session:
    """One connection's state and rules (revision 2, the stock dialect or revision 1).

    ``arbiter``: ``request(ident, now, takeover=False) -> (accepted, previous)``,
    ``touch(ident, now)``, ``is_owner(ident)``, ``release(ident) -> bool`` (as
    :class:`sim_robot.sim.Arbiter`); ``stop`` stops the wheels at once. The stock dialect has no
    ownership: every connection drives.
    """

    def __init__(self, board: Any, ident: str, *, dialect: str, arbiter: Any, stop: Callable[[], None],
                 clock: Callable[[], float], faults: Faults | None = None,
                 battery: dict[int, int | float] | None = None, owner_hung_up: Callable[[str | None], bool]
                 | None = None, on_refused: Callable[[], None] | None = None,
                 on_takeover: Callable[[str | None], None] | None = None) -> None:
        self.board = board
        self.ident = ident
        self.dialect = dialect
        self.arbiter = arbiter
        self._stop = stop
        self._clock = clock
        self.faults = faults
        self.battery = battery
        self._owner_hung_up = owner_hung_up
        self._on_refused = on_refused
        self._on_takeover = on_takeover
        self.extended = False  # after Y: $,reason errors
        self.stream_ms = (0, 0, 0)  # W: odometry, IR, ultrasonic periods (ms, 0 = off)
        self._stream_next = [0.0, 0.0, 0.0]
        self.t0 = clock()

    def error(self, reason: str) -> bytes:
        if self.dialect == "rev1":
            return encode_error(reason, "rev1")
        return encode_error(reason if self.extended and self.dialect == "agent" else None)

    def _permit(self, letter: str, now: float) -> bytes | None:
        """The ownership rule (our agent's dialects): None when the command may go on, else the
        reply."""
        if self.dialect not in DEADMAN_DIALECTS:
            return None
        if letter == "C":
            _, previous = self.arbiter.request(self.ident, now, takeover=True)
            self._stop()
            if previous is not None and previous != self.ident:
                log.warning("protocol server: %s claimed the wheels from %s", self.ident, previous)
                if self._on_takeover:
                    self._on_takeover(previous)
            return None
        if letter in (REV1_OWNER_LETTERS if self.dialect == "rev1" else OWNER_LETTERS):
            accepted, previous = self.arbiter.request(self.ident, now)
            if not accepted and self._owner_hung_up is not None and self._owner_hung_up(previous):
                accepted, previous = self.arbiter.request(self.ident, now)
            if not accepted:
                if self._on_refused:
                    self._on_refused()
                return self.error(NOT_OWNER)
            if previous is not None and previous != self.ident:
                log.warning("protocol server: %s takes control (%s was silent)", self.ident, previous)
                if self._on_takeover:
                    self._on_takeover(previous)
        return None

    def handle_line(self, item: bytes | ProtocolError) -> tuple[bytes | None, bool, str | None]:
        """(reply or None, was a valid command, fault applied) for one line."""
        if isinstance(item, ProtocolError):
            return self.error(error_reason(item, self.dialect)), False, None
        try:
            letter, args = parse_command(item, self.dialect)
        except ProtocolError as exc:
            return self.error(error_reason(exc, self.dialect)), False, None
        fault = None
        if self.faults is not None:
            if self.faults.silent:
                return None, False, "silent"
            fault = self.faults.next()
        now = self._clock()
        try:
            refused = self._permit(letter, now)
            if refused is not None:
                return refused, False, fault
            if letter == "Y":
                self.extended = True
                owner = self.arbiter.owner()
                mine = 1 if owner == self.ident else 0 if owner is None else -1
                reply = encode_reply("y", PROTOCOL_VERSION, int(round(self.arbiter.deadman_s * 1000)), mine)
            elif letter == "W":
                reply = self._stream_config(args, now)
            else:
                reply = answer(self.board, letter, args, now=now, dialect=self.dialect, battery=self.battery)
        except ProtocolError:
            return self.error("bad_args"), False, fault
        except Exception:  # noqa: BLE001 - board failure -> error reply, keep serving
            log.exception("protocol server: command %s failed", letter)
            return self.error("hw_error"), False, fault
        return Faults.spoil(fault, reply), True, fault

    def _stream_config(self, args: tuple[int, ...], now: float) -> bytes:
        if args == (0,):
            periods = (0, 0, 0)
        elif args == (1,):
            periods = (10, 20, 100)
        elif len(args) == 4 and args[0] == 1 and all(p == 0 or 10 <= p <= 10000 for p in args[1:]):
            periods = tuple(args[1:])
        else:
            raise ProtocolError("W: W,0, W,1 or W,1,o,i,u")
        self.stream_ms = periods
        self._stream_next = [now, now, now]
        return encode_reply("w", *periods)

    def stream_due(self, now: float) -> bytes:
        """The stream lines due at ``now`` (b"" when none or streaming is off)."""
        out = []
        t_ms = int((now - self.t0) * 1000)
        for k, period in enumerate(self.stream_ms):
            if not period or now < self._stream_next[k]:
                continue
            nxt = self._stream_next[k] + period / 1000.0
            self._stream_next[k] = nxt if nxt > now - period / 2000.0 else now + period / 1000.0
            try:
                if k == 0:
                    el, er = self.board.encoders()
                    sl, sr = self.board.wheel_speed_units()
                    out.append(encode_stream("o", t_ms, wrap_int32(int(el)), wrap_int32(int(er)), int(sl), int(sr)))
                elif k == 1:
                    values = list(self.board.proximity())
                    if len(values) == 8:
                        values += [SIM_GROUND] * IR_GROUND_COUNT
                    out.append(encode_stream("n", t_ms, *ir_values(values)))
                else:
                    out.append(encode_stream("g", t_ms, *us_cm(self.board.ultrasonic())))
            except Exception:  # noqa: BLE001 - a board failure skips the line
                log.exception("protocol server: stream line failed")
        return b"".join(out)

    def next_stream_at(self) -> float | None:
        due = [t for t, p in zip(self._stream_next, self.stream_ms) if p]
        return min(due) if due else None
#: simultaneous connections served (more are closed at once)
MAX_CLIENTS = 8


class ProtocolServer:
    """A TCP agent for one :class:`sim_robot.sim.Simulator`. Use :func:`serve_in_thread`."""

    def __init__(
        self,
        simulator: Any,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        dialect: str = "agent",
        deadman_s: float = DEADMAN_S,
        poll_s: float = 0.01,
        battery: dict[int, int | float] | None = None,
        clock: Callable[[], float] = time.monotonic,
        arbiter: Any = None,
        faults: Faults | None = None,
    ) -> None:
        from sim_robot.sim import Arbiter

        if dialect not in DIALECTS:
            raise ValueError(f"dialect must be one of {', '.join(DIALECTS)}, got {dialect!r}")
        self.simulator = simulator
        self.dialect = dialect
        self.deadman_s = float(deadman_s)
        self.poll_s = float(poll_s)
        self.battery = dict(DEFAULT_BATTERY if battery is None else battery)
        #: fault injection for tests (shared by every connection)
        self.faults = faults if faults is not None else Faults()
        self._clock = clock
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self.arbiter = arbiter if arbiter is not None else Arbiter(self.deadman_s)
        self._clients: list[_Client] = []
        self._threads: list[threading.Thread] = []
        self.deadman_trips = 0
        self.connections = 0
        self.refused = 0
        self.takeovers = 0
        sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, int(port)))
            sock.listen(4)
        except OSError:
            sock.close()
            raise
        sock.settimeout(0.1)
        self._sock = sock
        self.host = host
        self.port: int = sock.getsockname()[1]
        self._accept_thread = threading.Thread(target=self._accept_loop, name="kh4-proto-accept", daemon=True)

    def start(self) -> "ProtocolServer":
        self._accept_thread.start()
        return self

    def close(self) -> None:
        """Stop accepting, close the client (wheels stopped) and join the threads."""
        if self._closed.is_set():
            return
        self._closed.set()
        try:
            self._sock.close()
        except OSError:
            pass
        with self._lock:
            clients = list(self._clients)
        for client in clients:
            client.shutdown()
        if self._accept_thread.is_alive() and self._accept_thread is not threading.current_thread():
            self._accept_thread.join(timeout=2.0)
        for t in list(self._threads):
            if t is not threading.current_thread():
                t.join(timeout=2.0)

    def __enter__(self) -> "ProtocolServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def client_connected(self) -> bool:
        """Some connection is open."""
        with self._lock:
            return bool(self._clients)

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._clients)

    @property
    def owner(self) -> str | None:
        """The identity of the connection (or Zenoh controller) that owns the wheels."""
        return self.arbiter.owner()

    # -- threads --------------------------------------------------------------------------
    def _accept_loop(self) -> None:
        while not self._closed.is_set():
            try:
                conn, addr = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            if self._closed.is_set():
                conn.close()
                break
            with self._lock:
                self._clients = [c for c in self._clients if not c.closed]
                full = len(self._clients) >= MAX_CLIENTS
                if not full:
                    self.connections += 1
                    client = _Client(self, conn, addr, f"line:{addr[0]}:{addr[1]}#{self.connections}")
                    self._clients.append(client)
                self._threads = [t for t in self._threads if t.is_alive()]
            if full:
                log.warning("protocol server: %d connections open, refusing %s", MAX_CLIENTS, addr)
                try:
                    conn.close()
                except OSError:
                    pass
                continue
            t = threading.Thread(target=client.run, name=f"kh4-proto-client-{addr[1]}", daemon=True)
            with self._lock:
                self._threads.append(t)
            t.start()

    def _release(self, client: "_Client") -> None:
        """A client left: stop the wheels and free the ownership if it was the owner (our agent's
        dialects; the stock server keeps the wheels turning)."""
        if self.dialect in DEADMAN_DIALECTS and self.arbiter.release(client.ident):
            self._stop_wheels()
        with self._lock:
            if client in self._clients:
                self._clients.remove(client)

    def drop(self) -> None:
        """Close every open connection (as if the link broke); keep listening."""
        with self._lock:
            clients = list(self._clients)
        for client in clients:
            client.shutdown()

    def _stop_wheels(self) -> None:
        """The deadman's stop: at once where the simulator can (``halt``), else a zero command."""
        try:
            self.simulator.set_command(0.0, 0.0, self._clock())
            halt = getattr(self.simulator, "halt", None)
            if halt is not None:
                halt()
        except Exception:  # noqa: BLE001 - the simulator going away must not kill the server
            log.exception("protocol server: could not stop the wheels")

    def _owner_hung_up(self, owner: str | None) -> bool:
        """The owner is one of our connections and its peer has closed it (its thread has not
        noticed yet): release it now, so that a controller that reconnects is not refused."""
        if owner is None or not owner.startswith("line:"):
            return False
        with self._lock:
            client = next((c for c in self._clients if c.ident == owner), None)
        if client is not None and not client.peer_closed():
            return False
        if self.arbiter.release(owner):
            self._stop_wheels()
        return True

    def session(self, ident: str) -> Session:
        """The protocol state of a new connection ``ident``."""

        def refused() -> None:
            self.refused += 1

        def takeover(_previous) -> None:
            self.takeovers += 1

        return Session(self.simulator, ident, dialect=self.dialect, arbiter=self.arbiter, stop=self._stop_wheels,
                       clock=self._clock, faults=self.faults, battery=self.battery,
                       owner_hung_up=self._owner_hung_up, on_refused=refused, on_takeover=takeover)


class _Client:
    def __init__(self, server: ProtocolServer, conn: socket.socket, addr, ident: str) -> None:
        self.server = server
        self.conn = conn
        self.addr = addr
        self.ident = ident
        self.closed = False
        self._gone = threading.Event()

    def shutdown(self) -> None:
        self._gone.set()
        try:
            self.conn.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    def peer_closed(self) -> bool:
        """The peer closed the connection (EOF pending), seen without consuming anything."""
        if self.closed:
            return True
        try:
            readable, _, _ = select.select([self.conn], [], [], 0.0)
            return bool(readable) and self.conn.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
        except (OSError, ValueError):
            return True

    def run(self) -> None:
        server = self.server
        conn = self.conn
        session = server.session(self.ident)
        lines = LineAssembler(cr_ends=server.dialect != "rev1")  # revision 1: lines end with LF
        last_cmd = server._clock()
        armed = False
        agent = server.dialect in DEADMAN_DIALECTS
        try:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(1.0)  # bound on sendall to a client that does not read
            while not self._gone.is_set() and not server._closed.is_set():
                wait = server.poll_s
                due = session.next_stream_at()
                if due is not None:
                    wait = max(0.0, min(wait, due - server._clock()))
                readable, _, _ = select.select([conn], [], [], wait)
                if readable:
                    data = conn.recv(4096)
                    if not data:
                        break
                    for item in lines.feed(data):
                        reply, valid, fault = session.handle_line(item)
                        if fault == "drop":
                            raise ConnectionResetError("fault injected: drop")
                        if valid:
                            last_cmd = server._clock()
                            armed = True
                            if agent:
                                server.arbiter.touch(self.ident, last_cmd)
                        if reply is not None:
                            delay = server.faults.delay_s
                            if delay > 0:
                                time.sleep(delay)
                            conn.sendall(reply)
                stream = session.stream_due(server._clock())
                if stream:
                    conn.sendall(stream)
                if agent and armed and server._clock() - last_cmd > server.deadman_s:
                    armed = False
                    if server.arbiter.is_owner(self.ident):
                        server.deadman_trips += 1
                        log.warning("protocol server: deadman: %s silent for %.0f ms, wheels stopped",
                                    self.ident, server.deadman_s * 1000)
                        server._stop_wheels()
        except (OSError, ValueError):
            pass
        finally:
            self.closed = True
            try:
                conn.close()
            except OSError:
                pass
            server._release(self)


def serve_in_thread(simulator: Any, host: str = "127.0.0.1", port: int = 0, **kwargs: Any) -> ProtocolServer:
    """Serve the agent protocol for ``simulator`` on ``host:port`` (0: a free port) in threads.

    Returns the started :class:`ProtocolServer`; ``.port`` is the bound port, ``.close()``
    stops it. Keyword options: ``dialect`` (``"agent"``, revision 2, ``"kh4server"`` or
    ``"rev1"``),
    ``deadman_s`` (0.25), ``poll_s`` (0.01), ``battery`` (``{k: value}`` of ``V,k``), ``faults``
    (a :class:`Faults`), ``clock`` (the ``now`` passed to ``set_command``), ``arbiter``
    (a :class:`sim_robot.sim.Arbiter` shared with the Zenoh side; default: its own).
    """
    return ProtocolServer(simulator, host, port, **kwargs).start()
