"""Byte-line transports to the Khepera IV agent: TCP (Wi-Fi) and serial (USB, pyserial URLs).

One small interface, :class:`Transport`: ``open()``, ``close()``, ``request(line) -> reply``.
``request`` writes one command line and reads one reply line within ``timeout_s``; it raises
:class:`~hal.base.RobotDisconnected` when the link is closed, fails or the reply does not come
in time (the caller then reconnects; after a timeout a late reply could otherwise be taken for
the answer to the next command), and :class:`~hal.protocol.ProtocolError` for a reply line
longer than ``max_line``. Not thread-safe: one thread owns a transport (the backend's I/O
thread).

Pick one from a URL with :func:`transport_from_url`:
``tcp://HOST:PORT``, ``serial:///dev/ttyUSB0?baud=115200``, a device path, or any pyserial URL
(``loop://``, ``socket://HOST:PORT``, ``rfc2217://...``, ``spy://...``). The dialect prefix
(``kh4server+tcp://...``) and the URL options (``?stream=0``, ``?rev=1``) are the backend's:
:func:`hal.khepera4.parse_robot_url` strips them first.

Stream lines (``@...``, the agent's streaming mode) are never taken for replies: with a
``stream_sink`` they are handed to it (also those that arrive between requests, read by
:meth:`Transport.collect`), else dropped.

:class:`MemoryTransport` needs no socket: it is wired to a line-protocol server function in
this process (tests of a backend: no ports, no threads, no waiting).
"""

from __future__ import annotations

import abc
import socket
import time
import urllib.parse
from collections.abc import Callable

from hal.base import HalError, RobotDisconnected
from hal.protocol import BAUD_RATE, DEFAULT_TCP_PORT, MAX_LINE, LineAssembler, ProtocolError

__all__ = ["LinkTimeout", "MemoryTransport", "SerialTransport", "TcpTransport", "Transport", "transport_from_url"]

#: serial read granularity while waiting for a reply (seconds)
_SERIAL_POLL_S = 0.01


class LinkTimeout(RobotDisconnected):
    """No reply came within the transport's timeout (the link is closed after it)."""


class Transport(abc.ABC):
    """A request/reply line link. ``timeout_s`` bounds ``open`` and each ``request``."""

    def __init__(self, timeout_s: float = 0.2, max_line: int = MAX_LINE) -> None:
        if not (timeout_s > 0):
            raise HalError(f"timeout_s must be positive, got {timeout_s!r}")
        self.timeout_s = float(timeout_s)
        self.max_line = int(max_line)
        self._lines = LineAssembler(self.max_line)
        #: where stream lines (``@...``) go; None: dropped (and partial lines dropped per request)
        self.stream_sink: Callable[[bytes], None] | None = None

    @abc.abstractmethod
    def open(self) -> None:
        """Open the link; raise :class:`RobotDisconnected` within ``timeout_s`` if impossible."""

    @abc.abstractmethod
    def close(self) -> None:
        """Close the link (idempotent, never raises)."""

    @property
    @abc.abstractmethod
    def is_open(self) -> bool:
        """True between a successful ``open()`` and ``close()`` or a detected failure."""

    @abc.abstractmethod
    def _write(self, data: bytes) -> None: ...

    @abc.abstractmethod
    def _read_some(self, deadline: float) -> bytes:
        """Bytes available before ``deadline`` (monotonic); b"" on timeout; raise on EOF."""

    @abc.abstractmethod
    def _drain(self) -> bytes:
        """Input already received, without waiting (b"" when none)."""

    def request(self, line: bytes) -> bytes:
        """Send one line (a ``\\n`` is added if missing) and return the next reply line.

        Stream lines (``@...``, the agent's streaming mode) received meanwhile are not replies:
        they go to ``stream_sink`` (a callable taking the line) when one is set, else dropped."""
        if not self.is_open:
            raise RobotDisconnected(f"{self.describe()}: not open")
        if not line.endswith(b"\n"):
            line = line + b"\n"
        if self.stream_sink is None:
            self._lines.clear()
            self._drain()
        else:
            self.collect()  # stale replies dropped, stream lines kept, partial lines kept
        self._write(line)
        deadline = time.monotonic() + self.timeout_s
        while True:
            data = self._read_some(deadline)
            if data:
                reply = self._sort(data, want_reply=True)
                if reply is not None:
                    if isinstance(reply, ProtocolError):
                        raise reply
                    return reply
            elif time.monotonic() >= deadline:
                self.close()
                raise LinkTimeout(f"{self.describe()}: no reply within {self.timeout_s:.3f} s")

    def collect(self) -> None:
        """Read what has arrived (without waiting): stream lines go to ``stream_sink``, anything
        else is a stale reply and is dropped."""
        if not self.is_open:
            raise RobotDisconnected(f"{self.describe()}: not open")
        data = self._drain()
        if data:
            self._sort(data, want_reply=False)

    def _sort(self, data: bytes, want_reply: bool) -> bytes | ProtocolError | None:
        reply: bytes | ProtocolError | None = None
        sink = self.stream_sink
        for item in self._lines.feed(data):
            if isinstance(item, bytes) and item[:1] == b"@":
                if sink is not None:
                    sink(item)
                continue
            if want_reply and reply is None:
                reply = item
                if sink is None:
                    # the first complete item answers this request; anything after it is stale
                    self._lines.clear()
                    return reply
        return reply

    def describe(self) -> str:
        return type(self).__name__

    def __enter__(self) -> "Transport":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class TcpTransport(Transport):
    """The agent's TCP server (Wi-Fi), default port 50007."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_TCP_PORT, timeout_s: float = 0.2,
                 max_line: int = MAX_LINE) -> None:
        super().__init__(timeout_s, max_line)
        self.host = host
        self.port = int(port)
        self._sock: socket.socket | None = None

    def describe(self) -> str:
        return f"tcp://{self.host}:{self.port}"

    @property
    def is_open(self) -> bool:
        return self._sock is not None

    def open(self) -> None:
        self.close()
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        except OSError as exc:
            raise RobotDisconnected(f"{self.describe()}: {exc}") from exc
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass
        self._sock = sock
        self._lines.clear()

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass

    def _fail(self, exc: BaseException | str) -> RobotDisconnected:
        self.close()
        return RobotDisconnected(f"{self.describe()}: {exc}")

    def _write(self, data: bytes) -> None:
        assert self._sock is not None
        try:
            self._sock.settimeout(self.timeout_s)
            self._sock.sendall(data)
        except OSError as exc:  # includes socket.timeout
            raise self._fail(exc) from exc

    def _read_some(self, deadline: float) -> bytes:
        sock = self._sock
        if sock is None:
            raise RobotDisconnected(f"{self.describe()}: closed")
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return b""
        try:
            sock.settimeout(remaining)
            data = sock.recv(4096)
        except TimeoutError:
            return b""
        except OSError as exc:
            raise self._fail(exc) from exc
        if not data:
            raise self._fail("connection closed by the agent")
        return data

    def _drain(self) -> bytes:
        sock = self._sock
        if sock is None:
            return b""
        got = bytearray()
        try:
            sock.setblocking(False)
            while True:
                data = sock.recv(65536)
                if not data:
                    raise self._fail("connection closed by the agent")
                got += data
        except (BlockingIOError, InterruptedError):
            pass
        except OSError as exc:
            raise self._fail(exc) from exc
        finally:
            if self._sock is not None:
                self._sock.setblocking(True)
        return bytes(got)


class SerialTransport(Transport):
    """A serial port (115200 8N1 by default) or any pyserial URL, via ``serial_for_url``."""

    def __init__(self, url_or_device: str, baud: int = BAUD_RATE, timeout_s: float = 0.2,
                 max_line: int = MAX_LINE) -> None:
        super().__init__(timeout_s, max_line)
        self.url = url_or_device
        self.baud = int(baud)
        self._ser = None

    def describe(self) -> str:
        return f"serial:{self.url}@{self.baud}"

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def open(self) -> None:
        import serial  # pyserial; imported here so TCP-only users do not need it

        self.close()
        try:
            ser = serial.serial_for_url(
                self.url, baudrate=self.baud, bytesize=8, parity="N", stopbits=1,
                timeout=min(self.timeout_s, _SERIAL_POLL_S), write_timeout=self.timeout_s,
                do_not_open=True,
            )
            ser.open()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise RobotDisconnected(f"{self.describe()}: {exc}") from exc
        self._ser = ser
        self._lines.clear()

    def close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001 - closing must never raise
                pass

    def _fail(self, exc: BaseException | str) -> RobotDisconnected:
        self.close()
        return RobotDisconnected(f"{self.describe()}: {exc}")

    def _write(self, data: bytes) -> None:
        assert self._ser is not None
        try:
            self._ser.write(data)
            self._ser.flush()
        except Exception as exc:  # noqa: BLE001 - SerialException, SerialTimeoutException, OSError
            raise self._fail(exc) from exc

    def _read_some(self, deadline: float) -> bytes:
        ser = self._ser
        if ser is None:
            raise RobotDisconnected(f"{self.describe()}: closed")
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return b""
        try:
            # read() returns as soon as a byte is there, or after the short port timeout
            return ser.read(max(1, min(ser.in_waiting, 4096)))
        except Exception as exc:  # noqa: BLE001
            raise self._fail(exc) from exc

    def _drain(self) -> bytes:
        ser = self._ser
        if ser is None:
            return b""
        try:
            waiting = ser.in_waiting
            return ser.read(waiting) if waiting else b""
        except Exception as exc:  # noqa: BLE001
            raise self._fail(exc) from exc


class MemoryTransport(Transport):
    """A transport wired to an in-process line server: no socket, no thread, no waiting.

    ``connect()`` is called by :meth:`open` and returns the server side of one connection: a
    callable taking the bytes of one request line (with its ``\n``) and returning the reply
    bytes (one line, or anything: they go through the same line assembly as a socket's, so
    garbage and oversized lines behave as on a real link), or ``None`` for no reply (the
    request fails at once with :class:`LinkTimeout`: in memory nothing can arrive later). It
    may have a ``close()`` method, called when this side closes. ``connect()`` raising
    ``OSError`` (``ConnectionRefusedError``) is a refused connection; the server callable
    raising ``OSError`` or ``EOFError`` is a link closed by the peer.
    """

    def __init__(self, connect: Callable[[], Callable[[bytes], bytes | None]], timeout_s: float = 0.2,
                 max_line: int = MAX_LINE, name: str = "memory") -> None:
        super().__init__(timeout_s, max_line)
        self._connect = connect
        self.name = name
        self._peer: Callable[[bytes], bytes | None] | None = None
        self._pending = b""

    def describe(self) -> str:
        return f"memory://{self.name}"

    @property
    def is_open(self) -> bool:
        return self._peer is not None

    def open(self) -> None:
        self.close()
        try:
            peer = self._connect()
        except (OSError, EOFError) as exc:
            raise RobotDisconnected(f"{self.describe()}: {exc or type(exc).__name__}") from exc
        self._peer = peer
        self._pending = b""
        self._lines.clear()

    def close(self) -> None:
        peer, self._peer = self._peer, None
        self._pending = b""
        closer = getattr(peer, "close", None)
        if callable(closer):
            try:
                closer()
            except Exception:  # noqa: BLE001 - closing must never raise
                pass

    def _write(self, data: bytes) -> None:
        peer = self._peer
        if peer is None:
            raise RobotDisconnected(f"{self.describe()}: closed")
        try:
            reply = peer(data)
        except (OSError, EOFError) as exc:
            self.close()
            raise RobotDisconnected(f"{self.describe()}: connection closed by the peer ({exc or type(exc).__name__})") \
                from exc
        self._pending += reply or b""

    def _read_some(self, deadline: float) -> bytes:
        if self._peer is None:
            raise RobotDisconnected(f"{self.describe()}: closed")
        data, self._pending = self._pending, b""
        if not data:  # in memory, a reply that is not there now never comes
            self.close()
            raise LinkTimeout(f"{self.describe()}: no reply")
        return data

    def _drain(self) -> bytes:
        data, self._pending = self._pending, b""
        return data


def transport_from_url(url: str, timeout_s: float = 0.2, max_line: int = MAX_LINE) -> Transport:
    """A transport from a URL.

    - ``tcp://HOST[:PORT]`` -> :class:`TcpTransport` (port 50007 by default)
    - ``serial:///dev/ttyUSB0?baud=115200`` or a bare device path -> :class:`SerialTransport`
    - any other pyserial URL (``loop://``, ``socket://``, ``rfc2217://``, ``spy://``, ...) ->
      :class:`SerialTransport` handing the URL to ``serial_for_url``
    """
    if not isinstance(url, str) or not url:
        raise HalError(f"bad robot URL {url!r}")
    parsed = urllib.parse.urlsplit(url)
    if parsed.scheme == "tcp":
        if not parsed.hostname:
            raise HalError(f"bad robot URL {url!r}: no host")
        try:
            port = parsed.port or DEFAULT_TCP_PORT
        except ValueError as exc:
            raise HalError(f"bad robot URL {url!r}: {exc}") from exc
        return TcpTransport(parsed.hostname, port, timeout_s, max_line)
    if parsed.scheme == "serial":
        query = urllib.parse.parse_qs(parsed.query)
        try:
            baud = int(query.get("baud", query.get("baudrate", [BAUD_RATE]))[0])
        except ValueError as exc:
            raise HalError(f"bad robot URL {url!r}: {exc}") from exc
        device = parsed.path or parsed.netloc
        if not device:
            raise HalError(f"bad robot URL {url!r}: no device")
        return SerialTransport(device, baud, timeout_s, max_line)
    if "://" in url or url.startswith("/") or url.upper().startswith("COM"):
        return SerialTransport(url, BAUD_RATE, timeout_s, max_line)
    raise HalError(f"bad robot URL {url!r}: use tcp://HOST:PORT, serial:///dev/DEVICE or a pyserial URL")
