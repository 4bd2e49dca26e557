"""The Khepera IV line protocol, its three dialects: pure encoding and parsing, no I/O.

Three dialects share one wire format (docs/agent-protocol.md is the reference):

- ``agent``: revision 2, what our C agent ``khepera-agent`` (agent/) and
  ``sim_robot --protocol-port`` speak: K-Team's stock letters ``B D E G I M N R V`` with the stock
  replies, plus the extensions ``C`` (claim), ``Q`` (set the encoders), ``W`` (streaming) and
  ``Y`` (hello, after which errors carry a reason: ``$,<reason>``);
- ``kh4server``: K-Team's stock serial command server (libkhepera templates), exactly: the
  stock letters only, every error ``$``, no deadman, no ownership;
- ``rev1``: revision 1, our first protocol, still spoken by ``khepera-agent --protocol 1`` and
  ``sim_robot --protocol rev1`` for the controllers written for it: ``B C D E G H N V``,
  encoders on ``H``, ``G,l,r`` sets them, ``N`` gives the 8 ring IR values, ``V`` the battery in
  one reply, ``z,<reason>`` errors, every line ends in ``\\n``; ownership and the deadman as in
  revision 2, no streaming, no ultrasonic. Every function below takes ``dialect="rev1"`` for it.

Shape of a line: one ASCII letter, then zero or more comma-separated signed decimal integers.
Commands are upper-case letters, replies the same letter in lower case and end in ``\\r\\n``
(``\\n`` in revision 1); an error reply is ``$`` (``$,<reason>`` after ``Y``; ``z,<reason>`` in
revision 1); stream lines start with ``@``. The one non-integer field is the version letter of
the revision-2 and stock ``b`` reply (``b,E,2``).

Figures (libkhepera ``kb_khepera4.h``): ``KH4_PULSE_TO_MM`` 0.006781 mm per encoder pulse,
``KH4_SPEED_TO_MM_S`` 0.6781 mm/s per speed unit (pulses per 10 ms, ``KH4_TIME_BTWN``),
``KH4_MAX_IR_VALUE`` 1024 (10-bit IR readings); ultrasonic ranges in cm.

Every parser here raises only :class:`ProtocolError` whatever bytes it is given.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

from hal.base import HalError
from nav.robot import PULSE_TO_MM, SPEED_UNIT_MM_S

__all__ = [
    "AGENT_ERROR",
    "AGENT_LETTERS",
    "ARG_COUNTS",
    "BAUD_RATE",
    "DEADMAN_S",
    "DEADMAN_DIALECTS",
    "DEFAULT_TCP_PORT",
    "DIALECTS",
    "ERROR_REASONS",
    "EXTENSION_LETTERS",
    "INT32_MAX",
    "INT32_MIN",
    "IR_COUNT",
    "IR_GROUND_COUNT",
    "IR_MAX",
    "IR_RING_COUNT",
    "MAX_LINE",
    "MAX_SPEED_UNITS",
    "NOT_OWNER",
    "PROTOCOL_VERSION",
    "PULSE_TO_MM",
    "REPLY_COUNTS",
    "REV1_ARG_COUNTS",
    "REV1_ERROR",
    "REV1_ERROR_REASONS",
    "REV1_REPLY_COUNTS",
    "REV1_VERSION",
    "SPEED_UNIT_MM_S",
    "STOCK_LETTERS",
    "STREAM_COUNTS",
    "UNSUPPORTED_LETTERS",
    "US_COUNT",
    "AgentError",
    "LineAssembler",
    "ProtocolError",
    "encode_claim",
    "encode_command",
    "encode_error",
    "encode_reply",
    "encode_set_counters",
    "encode_set_speed",
    "encode_stream",
    "error_reason",
    "firmware_byte",
    "ir_values",
    "is_rev1_error",
    "mm_s_to_units",
    "mm_to_pulses",
    "parse_command",
    "parse_hello",
    "parse_reply",
    "parse_stream",
    "pulses_to_mm",
    "units_to_mm_s",
    "us_values",
    "wrap_int32",
]

#: protocol revision of our agent (first field of the ``y`` hello reply)
PROTOCOL_VERSION = 2
#: longest accepted line in bytes, terminator included
MAX_LINE = 128
#: default TCP port of the agent
DEFAULT_TCP_PORT = 50007
#: serial line speed (8N1), as K-Team's kh4server
BAUD_RATE = 115200
#: the agent stops the wheels when no valid command arrived from the owner for this long (s)
DEADMAN_S = 0.25
#: largest wheel speed the agent accepts, firmware units (1500 * 0.6781 = 1017 mm/s)
MAX_SPEED_UNITS = 1500
#: IR values of ``N``: 8 ring sensors then 4 ground sensors
IR_RING_COUNT = 8
IR_GROUND_COUNT = 4
IR_COUNT = IR_RING_COUNT + IR_GROUND_COUNT
#: largest IR reading (10 bits)
IR_MAX = 1023
#: ultrasonic values of ``G`` (cm): left 90, left 45, front, right 45, right 90 degrees
US_COUNT = 5
INT32_MIN = -(2**31)
INT32_MAX = 2**31 - 1
#: first character of an error reply
AGENT_ERROR = "$"

#: the dialects a server or the backend may speak: revision 2 of our agent, K-Team's stock server,
#: revision 1 of our agent
DIALECTS = ("agent", "kh4server", "rev1")
#: the dialects whose robot side has an owner and a deadman (the stock server has neither)
DEADMAN_DIALECTS = frozenset({"agent", "rev1"})
#: the stock kh4server letters this project uses (both dialects)
STOCK_LETTERS = frozenset("BDEGIMNRV")
#: our agent's extensions, on letters the stock server does not use
EXTENSION_LETTERS = frozenset("CQWY")
#: every command letter of revision 2
AGENT_LETTERS = STOCK_LETTERS | EXTENSION_LETTERS
#: stock kh4server letters our agent (and the simulator) does not serve: ``$,unsupported``
UNSUPPORTED_LETTERS = frozenset("AFHJKLOPSTUXZ")

#: number of integer arguments of each command (``W`` takes 1 or 4: see parse_command)
ARG_COUNTS: dict[str, int | tuple[int, ...]] = {
    "B": 0, "D": 2, "E": 0, "G": 0, "I": 0, "M": 0, "N": 0, "R": 0, "V": 1,
    "C": 0, "Q": 2, "W": (1, 4), "Y": 0,
}
#: number of fields of each reply (``b`` counts as one: the firmware byte, see firmware_byte)
REPLY_COUNTS: dict[str, int] = {
    "b": 1, "d": 0, "e": 2, "g": US_COUNT, "i": 0, "m": 0, "n": IR_COUNT, "r": 2, "v": 1,
    "c": 0, "q": 0, "w": 3, "y": 3,
}
#: fields of each stream line (after ``@``): the agent clock (ms) then the values
STREAM_COUNTS: dict[str, int] = {"o": 5, "n": 1 + IR_COUNT, "g": 1 + US_COUNT}

#: error reasons the agent sends after ``Y`` (``$,<reason>``)
ERROR_REASONS = ("unknown_command", "unsupported", "bad_args", "line_too_long", "empty_line", "not_owner",
                 "hw_error")
#: the reason of a command refused because another connection owns the wheels
NOT_OWNER = "not_owner"
#: ``V,k``: battery fields (0 voltage mV ... 7 status byte)
BATTERY_FIELDS = ("voltage_mv", "current_ma", "average_current_ma", "capacity_mah", "temperature_c",
                  "percent", "charging", "status")

#: revision 1 (docs/agent-protocol.md, "Revision 1"): its number (first field of ``b``), its
#: commands and their argument counts, its replies and their field counts, its error letter and
#: reasons. ``V`` -> ``v,mV,percent,charging``; ``B`` -> ``b,1,firmware_byte`` (-1: no board)
REV1_VERSION = 1
REV1_ARG_COUNTS: dict[str, int] = {"B": 0, "C": 0, "D": 2, "E": 0, "G": 2, "H": 0, "N": 0, "V": 0}
REV1_REPLY_COUNTS: dict[str, int] = {"b": 2, "c": 0, "d": 0, "e": 2, "g": 0, "h": 2, "n": IR_RING_COUNT, "v": 3}
REV1_ERROR = "z"
REV1_ERROR_REASONS = ("unknown_command", "bad_args", "line_too_long", "hw_error", "not_owner")

_DIGITS = frozenset(b"0123456789")
_MAX_INT_CHARS = 11  # sign + 10 digits covers int32


class ProtocolError(HalError):
    """A line that does not follow the protocol (garbled, truncated, unexpected, too long)."""


class AgentError(ProtocolError):
    """The robot answered ``$`` (``$,<reason>``; ``z,<reason>`` in revision 1): it refused the
    command."""

    def __init__(self, reason: str) -> None:
        super().__init__(f"agent error: {reason}")
        self.reason = reason


class _CommandError(ProtocolError):
    """A ProtocolError that knows which ``$,<reason>`` an agent answers for it."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


# -- units ---------------------------------------------------------------------------------
def _finite(value: float, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"{what} is not a number: {value!r}") from exc
    if not math.isfinite(v):
        raise ProtocolError(f"{what} is not finite: {value!r}")
    return v


def mm_s_to_units(v: float, limit: int = MAX_SPEED_UNITS) -> int:
    """mm/s to firmware speed units (0.6781 mm/s each), rounded, clamped to +-``limit``.

    Raises :class:`ProtocolError` for NaN or infinite speeds (never sends garbage).
    """
    units = round(_finite(v, "wheel speed") / SPEED_UNIT_MM_S)
    return max(-limit, min(limit, units))


def units_to_mm_s(units: int) -> float:
    """Firmware speed units to mm/s."""
    return units * SPEED_UNIT_MM_S


def pulses_to_mm(pulses: int) -> float:
    """Encoder pulses to mm (0.006781 mm per pulse)."""
    return pulses * PULSE_TO_MM


def mm_to_pulses(mm: float) -> int:
    """mm to the nearest whole number of encoder pulses."""
    return round(_finite(mm, "distance") / PULSE_TO_MM)


def wrap_int32(value: int) -> int:
    """Wrap an integer to the signed 32-bit range, as the motor board's counters do."""
    return ((int(value) - INT32_MIN) % 2**32) + INT32_MIN


def firmware_byte(letter: str, revision: int) -> int:
    """The ``kh4_revision`` byte from the ``b,<letter>,<revision>`` fields (``E``, 2 -> 0x42)."""
    return ((ord(letter) - ord("A")) << 4) | (int(revision) & 0x0F)


# -- encoding ------------------------------------------------------------------------------
def _as_int(value: int | float) -> int:
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    return round(_finite(value, "field"))


def _fields(values: Iterable[int]) -> list[str]:
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ProtocolError(f"field must be an int, got {v!r}")
        if not INT32_MIN <= v <= INT32_MAX:
            raise ProtocolError(f"field out of the int32 range: {v}")
        out.append(str(v))
    return out


def _line(parts: list[str], end: str) -> bytes:
    line = (",".join(parts) + end).encode("ascii")
    if len(line) > MAX_LINE:
        raise ProtocolError(f"line longer than {MAX_LINE} bytes")
    return line


def _check_dialect(dialect: str) -> bool:
    """True for revision 1; raises for a dialect this module does not know."""
    if dialect not in DIALECTS:
        raise ProtocolError(f"unknown dialect {dialect!r} (one of {', '.join(DIALECTS)})")
    return dialect == "rev1"


def _arg_counts(dialect: str) -> dict[str, int | tuple[int, ...]]:
    return REV1_ARG_COUNTS if _check_dialect(dialect) else ARG_COUNTS  # type: ignore[return-value]


def _count_ok(letter: str, n: int, dialect: str = "agent") -> bool:
    want = _arg_counts(dialect)[letter]
    return n in want if isinstance(want, tuple) else n == want


def encode_command(letter: str, *args: int, dialect: str = "agent") -> bytes:
    """A command line, ``\\n``-terminated, e.g. ``encode_command("R") == b"R\\n"``,
    ``encode_command("H", dialect="rev1") == b"H\\n"``."""
    counts = _arg_counts(dialect)
    if letter not in counts:
        raise ProtocolError(f"unknown command {letter!r}")
    if not _count_ok(letter, len(args), dialect):
        raise ProtocolError(f"command {letter} takes {counts[letter]} arguments")
    return _line([letter, *_fields(args)], "\n")


def encode_set_speed(l_units: int, r_units: int) -> bytes:
    """``D,l,r``: set the wheel speeds in firmware units (clamped to +-MAX_SPEED_UNITS)."""
    lo, hi = -MAX_SPEED_UNITS, MAX_SPEED_UNITS
    return encode_command("D", max(lo, min(hi, _as_int(l_units))), max(lo, min(hi, _as_int(r_units))))


def encode_claim() -> bytes:
    """``C``: claim the wheels (the agent zeroes them and makes this connection the owner)."""
    return encode_command("C")


def encode_set_counters(l_pulses: int = 0, r_pulses: int = 0, dialect: str = "agent") -> bytes:
    """``Q,l,r``: set the encoder counters (agent extension; ``I`` resets them on revision 2 and
    the stock server); ``G,l,r`` in revision 1."""
    letter = "G" if _check_dialect(dialect) else "Q"
    return encode_command(letter, _as_int(l_pulses), _as_int(r_pulses), dialect=dialect)


def _reply_counts(dialect: str) -> dict[str, int]:
    return REV1_REPLY_COUNTS if _check_dialect(dialect) else REPLY_COUNTS


def encode_reply(letter: str, *values: int, dialect: str = "agent") -> bytes:
    """A reply line, ``\\r\\n``-terminated: ``encode_reply("r", 10, 12) == b"r,10,12\\r\\n"``;
    ``encode_reply("b", 0x42) == b"b,E,2\\r\\n"`` (the firmware byte). Revision 1: ``\\n``-terminated,
    ``encode_reply("b", 1, 66, dialect="rev1") == b"b,1,66\\n"``."""
    counts = _reply_counts(dialect)
    if letter not in counts:
        raise ProtocolError(f"unknown reply {letter!r}")
    if len(values) != counts[letter]:
        raise ProtocolError(f"reply {letter} has {counts[letter]} fields")
    if dialect == "rev1":
        return _line([letter, *_fields(values)], "\n")
    if letter == "b":
        byte = values[0]
        if isinstance(byte, bool) or not isinstance(byte, int) or not 0 <= byte <= 0xFF:
            raise ProtocolError(f"firmware byte must be 0..255, got {byte!r}")
        return _line(["b", chr(ord("A") + (byte >> 4)), str(byte & 0x0F)], "\r\n")
    return _line([letter, *_fields(values)], "\r\n")


def encode_stream(kind: str, t_ms: int, *values: int) -> bytes:
    """A stream line: ``@o,t,el,er,sl,sr``, ``@n,t,12 values``, ``@g,t,5 values``."""
    if kind not in STREAM_COUNTS:
        raise ProtocolError(f"unknown stream line {kind!r}")
    if 1 + len(values) != STREAM_COUNTS[kind]:
        raise ProtocolError(f"stream line {kind} has {STREAM_COUNTS[kind]} fields")
    return _line(["@" + kind, *_fields((t_ms, *values))], "\r\n")


def encode_error(reason: str | None = None, dialect: str = "agent") -> bytes:
    """``$`` (stock), or ``$,<reason>`` (after ``Y``); revision 1: ``z,<reason>\\n`` (always a
    reason). The reason is reduced to ``[a-z0-9_]`` and 32 characters."""
    rev1 = _check_dialect(dialect)
    if reason is None and not rev1:
        return b"$\r\n"
    clean = "".join(c if (c.isascii() and (c.isalnum() or c == "_")) else "_" for c in (reason or "").lower())
    if rev1:
        return f"{REV1_ERROR},{clean[:32] or 'error'}\n".encode("ascii")
    return f"$,{clean[:32] or 'error'}\r\n".encode("ascii")


# -- parsing -------------------------------------------------------------------------------
def _strip_terminator(line: bytes) -> bytes:
    if not isinstance(line, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"a line must be bytes, got {type(line).__name__}")
    line = bytes(line)
    if len(line) > MAX_LINE:
        raise _CommandError("line_too_long", f"line longer than {MAX_LINE} bytes ({len(line)})")
    if line.endswith(b"\n"):
        line = line[:-1]
    if line.endswith(b"\r"):
        line = line[:-1]
    if b"\n" in line or b"\r" in line:
        raise ProtocolError("more than one line")
    return line


def _parse_int(field: bytes) -> int:
    if not field or len(field) > _MAX_INT_CHARS:
        raise ProtocolError(f"bad integer field {field[:16]!r}")
    digits = field[1:] if field[:1] in (b"-", b"+") else field
    if not digits or not all(b in _DIGITS for b in digits):
        raise ProtocolError(f"bad integer field {field[:16]!r}")
    value = int(digits.decode("ascii"))
    if field[:1] == b"-":
        value = -value
    if not INT32_MIN <= value <= INT32_MAX:
        raise ProtocolError(f"integer field out of the int32 range: {field[:16]!r}")
    return value


def _split(line: bytes) -> tuple[str, list[bytes]]:
    body = _strip_terminator(line)
    if not body:
        raise _CommandError("empty_line", "empty line")
    head = body[:1]
    if head not in (b"$", b"@") and not (b"A"[0] <= head[0] <= b"Z"[0] or b"a"[0] <= head[0] <= b"z"[0]):
        raise _CommandError("unknown_command", f"line does not start with a letter: {body[:16]!r}")
    rest = body[1:]
    if not rest:
        return head.decode("ascii"), []
    if head == b"@":
        if not (b"a"[0] <= rest[0] <= b"z"[0]) or rest[1:2] not in (b",", b""):
            raise ProtocolError(f"bad stream line {body[:16]!r}")
        tail = rest[2:]
        return "@" + rest[:1].decode("ascii"), tail.split(b",") if rest[1:2] else []
    if rest[:1] != b",":
        raise _CommandError("bad_args", f"expected ',' after the letter: {body[:16]!r}")
    return head.decode("ascii"), rest[1:].split(b",")


def parse_reply(line: bytes, expect: str, dialect: str = "agent") -> tuple[int, ...]:
    """Check a reply line against the expected letter and return its integer fields.

    ``expect`` is the reply letter (``"r"``) or the command letter (``"R"``). ``b`` returns
    ``(firmware_byte,)`` (revision 1: ``(protocol_revision, firmware_byte)``). A ``$`` /
    ``$,<reason>`` reply (revision 1: ``z,<reason>``) raises :class:`AgentError` (reason
    ``"error"`` for a bare ``$``); anything malformed (wrong letter, truncated, non-integer or
    out-of-range field, wrong field count, oversized line, a stream line) raises
    :class:`ProtocolError`.
    """
    rev1 = _check_dialect(dialect)
    counts = _reply_counts(dialect)
    want = str(expect).lower()
    if want not in counts:
        raise ProtocolError(f"no such reply letter {expect!r}")
    letter, fields = _split(line)
    if letter == (REV1_ERROR if rev1 else AGENT_ERROR):
        reason = b",".join(fields).decode("ascii", "replace")[:32] if fields else "error"
        raise AgentError(reason)
    if letter != want:
        raise ProtocolError(f"expected reply {want!r}, got {letter!r}")
    if want == "b" and not rev1:
        if len(fields) != 2 or len(fields[0]) != 1 or not b"A"[0] <= fields[0][0] <= b"P"[0]:
            raise ProtocolError(f"bad revision reply {bytes(line)[:32]!r}")
        rev = _parse_int(fields[1])
        if not 0 <= rev <= 15:
            raise ProtocolError(f"bad revision number {rev}")
        return (firmware_byte(fields[0].decode("ascii"), rev),)
    values = tuple(_parse_int(f) for f in fields)
    if len(values) != counts[want]:
        raise ProtocolError(f"reply {want!r} needs {counts[want]} fields, got {len(values)}")
    return values


def is_rev1_error(line: bytes) -> bool:
    """Whether a reply line is a revision-1 error (``z,<reason>``): what a revision-1 agent
    answers to the revision-2 hello ``Y``."""
    return isinstance(line, (bytes, bytearray)) and bytes(line[:2]) == b"z,"


def parse_hello(line: bytes) -> tuple[int, int, int]:
    """The ``y,revision,deadman_ms,owner`` hello reply; ``(revision, deadman_ms, owner)``."""
    revision, deadman_ms, owner = parse_reply(line, "y")
    if owner not in (-1, 0, 1) or deadman_ms < 0:
        raise ProtocolError(f"bad hello reply {bytes(line)[:32]!r}")
    return revision, deadman_ms, owner


def parse_stream(line: bytes) -> tuple[str, int, tuple[int, ...]]:
    """A stream line: ``b"@o,5120,1621,1623,295,295"`` -> ``("o", 5120, (1621, 1623, 295, 295))``."""
    letter, fields = _split(line)
    if not letter.startswith("@") or letter[1:] not in STREAM_COUNTS:
        raise ProtocolError(f"not a stream line: {bytes(line)[:16]!r}")
    kind = letter[1:]
    values = tuple(_parse_int(f) for f in fields)
    if len(values) != STREAM_COUNTS[kind]:
        raise ProtocolError(f"stream line {kind!r} needs {STREAM_COUNTS[kind]} fields, got {len(values)}")
    return kind, values[0], values[1:]


def parse_command(line: bytes, dialect: str = "agent") -> tuple[str, tuple[int, ...]]:
    """Server side: ``b"D,100,-100\\n"`` -> ``("D", (100, -100))``.

    Raises :class:`ProtocolError` for unknown letters (``unsupported`` for the stock letters
    this project does not serve; with ``dialect="kh4server"`` the extensions ``C Q W Y`` are
    unknown; with ``dialect="rev1"`` every letter but ``B C D E G H N V`` is unknown), wrong
    argument counts, non-integer or out-of-range arguments, empty and oversized lines. The
    reason to send back is :func:`error_reason` of the exception (with the same dialect).
    """
    letter, fields = _split(line)
    rev1 = _check_dialect(dialect)
    if not rev1 and letter in UNSUPPORTED_LETTERS:
        raise _CommandError("unsupported", f"command {letter!r} is not served")
    known = REV1_ARG_COUNTS if rev1 else AGENT_LETTERS if dialect == "agent" else STOCK_LETTERS
    if letter not in known:
        raise _CommandError("unknown_command", f"unknown command {letter!r}")
    try:
        args = tuple(_parse_int(f) for f in fields)
    except ProtocolError as exc:
        raise _CommandError("bad_args", str(exc)) from exc
    if not (len(args) == REV1_ARG_COUNTS[letter] if rev1 else _count_ok(letter, len(args))):
        counts = REV1_ARG_COUNTS if rev1 else ARG_COUNTS
        raise _CommandError("bad_args", f"{letter} takes {counts[letter]} arguments, got {len(args)}")
    return letter, args


def error_reason(exc: ProtocolError, dialect: str = "agent") -> str:
    """The ``$,<reason>`` (revision 1: ``z,<reason>``) token an agent answers for a command that
    failed to parse. Revision 1 has no ``unsupported`` (it is ``unknown_command``) and no
    ``empty_line`` (``bad_args``)."""
    reason = getattr(exc, "reason", None)
    if _check_dialect(dialect):
        if reason == "unsupported":
            return "unknown_command"
        return reason if reason in REV1_ERROR_REASONS else "bad_args"
    return reason if reason in ERROR_REASONS else "bad_args"


# -- framing -------------------------------------------------------------------------------
class LineAssembler:
    """Split a byte stream into lines of at most ``max_line`` bytes (terminator included).

    ``feed(data)`` returns the complete items found: ``bytes`` lines (terminator kept) or a
    :class:`ProtocolError` instance for a line that grew past ``max_line``; the rest of such a
    line, up to its terminator, is discarded so the stream resynchronises on the next line.
    A line ends with ``\\n``; with ``cr_ends=True`` (the agent's side) also with a ``\\r``, and a
    ``\\n`` right after a ``\\r`` ends the same line.
    """

    def __init__(self, max_line: int = MAX_LINE, cr_ends: bool = False) -> None:
        self.max_line = max_line
        self.cr_ends = bool(cr_ends)
        self._buf = bytearray()
        self._discarding = False
        self._after_cr = False

    def _find_end(self, data: bytes, start: int) -> int:
        nl = data.find(b"\n", start)
        if not self.cr_ends:
            return nl
        cr = data.find(b"\r", start)
        if cr < 0:
            return nl
        return cr if nl < 0 else min(cr, nl)

    def feed(self, data: bytes) -> list[bytes | ProtocolError]:
        out: list[bytes | ProtocolError] = []
        start = 0
        data = bytes(data)
        if self.cr_ends and self._after_cr and data[:1] == b"\n":
            start = 1
        self._after_cr = False
        while start < len(data):
            end_at = self._find_end(data, start)
            end = len(data) if end_at < 0 else end_at + 1
            chunk = data[start:end]
            start = end
            if self.cr_ends and end_at >= 0 and data[end_at:end_at + 1] == b"\r":
                if data[end:end + 1] == b"\n":
                    chunk += b"\n"
                    start = end + 1
                elif end == len(data):
                    self._after_cr = True
            if self._discarding:
                if end_at >= 0:
                    self._discarding = False
                continue
            self._buf += chunk
            if len(self._buf) > self.max_line + (1 if chunk.endswith(b"\r\n") else 0):
                self._buf.clear()
                out.append(_CommandError("line_too_long", f"line longer than {self.max_line} bytes"))
                self._discarding = end_at < 0
                continue
            if end_at >= 0:
                out.append(bytes(self._buf))
                self._buf.clear()
        return out

    def clear(self) -> None:
        """Forget any partial line (after a reconnect or a timeout)."""
        self._buf.clear()
        self._discarding = False
        self._after_cr = False

    @property
    def pending(self) -> int:
        """Bytes of an incomplete line held."""
        return len(self._buf)


def ir_values(values: Sequence[int], count: int = IR_COUNT) -> tuple[int, ...]:
    """Clamp IR readings to 0..IR_MAX and check there are ``count`` of them (IR_COUNT: 8 ring +
    4 ground; IR_RING_COUNT for revision 1's ``N``)."""
    if len(values) != count:
        raise ProtocolError(f"{count} IR values expected, got {len(values)}")
    return tuple(max(0, min(IR_MAX, int(v))) for v in values)


def us_values(values: Sequence[int]) -> tuple[int, ...]:
    """Clamp ultrasonic readings (cm) to 0..65535 and check there are US_COUNT of them."""
    if len(values) != US_COUNT:
        raise ProtocolError(f"{US_COUNT} ultrasonic values expected, got {len(values)}")
    return tuple(max(0, min(0xFFFF, int(v))) for v in values)
