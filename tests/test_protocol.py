"""hal.protocol: units, encoding, parsing, framing, and fuzzing of the parsers."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hal.base import HalError
from hal.protocol import (
    ARG_COUNTS,
    INT32_MAX,
    INT32_MIN,
    MAX_LINE,
    MAX_SPEED_UNITS,
    REPLY_COUNTS,
    REV1_ARG_COUNTS,
    REV1_REPLY_COUNTS,
    AgentError,
    LineAssembler,
    ProtocolError,
    encode_command,
    encode_error,
    encode_reply,
    encode_set_counters,
    encode_set_speed,
    encode_stream,
    error_reason,
    mm_s_to_units,
    mm_to_pulses,
    parse_command,
    parse_hello,
    parse_reply,
    parse_stream,
    pulses_to_mm,
    units_to_mm_s,
    wrap_int32,
)

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# -- units ----------------------------------------------------------------------------------
def test_speed_units_from_kb_khepera4_h():
    assert mm_s_to_units(200.0) == 295  # 200 / 0.6781 = 294.94
    assert mm_s_to_units(-200.0) == -295
    assert mm_s_to_units(0.0) == 0
    assert mm_s_to_units(0.3) == 0
    assert mm_s_to_units(0.6781) == 1
    assert units_to_mm_s(295) == pytest.approx(200.04, abs=0.01)
    assert units_to_mm_s(1) == pytest.approx(0.6781)


def test_speed_units_clamped_to_firmware_range():
    assert MAX_SPEED_UNITS == 1500
    assert mm_s_to_units(1e6) == MAX_SPEED_UNITS
    assert mm_s_to_units(-1e6) == -MAX_SPEED_UNITS
    assert mm_s_to_units(2000.0, limit=400) == 400


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "fast", None])
def test_speed_units_refuse_non_numbers(bad):
    with pytest.raises(ProtocolError):
        mm_s_to_units(bad)


def test_pulses():
    assert pulses_to_mm(147471) == pytest.approx(1000.0, abs=0.01)  # 1 m = 147471 pulses
    assert mm_to_pulses(1000.0) == 147471
    assert pulses_to_mm(-1) == pytest.approx(-0.006781)


def test_wrap_int32():
    assert wrap_int32(INT32_MAX + 1) == INT32_MIN
    assert wrap_int32(INT32_MIN - 1) == INT32_MAX
    assert wrap_int32(5) == 5
    assert wrap_int32(-5) == -5


def test_protocol_error_is_a_hal_error():
    assert issubclass(ProtocolError, HalError)
    assert issubclass(AgentError, ProtocolError)


# -- encoding -------------------------------------------------------------------------------
def test_encode_commands():
    assert encode_set_speed(295, -295) == b"D,295,-295\n"
    assert encode_set_speed(mm_s_to_units(200), mm_s_to_units(200)) == b"D,295,295\n"
    assert encode_set_speed(5000, -5000) == b"D,1500,-1500\n"
    assert encode_set_speed(10.4, -0.6) == b"D,10,-1\n"
    assert encode_command("R") == b"R\n"
    assert encode_command("E") == b"E\n"
    assert encode_command("V", 0) == b"V,0\n"
    assert encode_command("W", 1, 10, 20, 100) == b"W,1,10,20,100\n"
    assert encode_command("W", 0) == b"W,0\n"
    assert encode_set_counters() == b"Q,0,0\n"
    assert encode_set_counters(-3, 7) == b"Q,-3,7\n"
    for bad in ("X", "H", "Z"):  # revision 1's H, and stock letters we do not send
        with pytest.raises(ProtocolError):
            encode_command(bad)
    with pytest.raises(ProtocolError):
        encode_command("D", 1)
    with pytest.raises(ProtocolError):
        encode_command("W", 1, 2)
    with pytest.raises(ProtocolError):
        encode_set_speed(math.nan, 0)
    with pytest.raises(ProtocolError):
        encode_set_counters(2**40, 0)


def test_encode_replies():
    assert encode_reply("d") == b"d\r\n"
    assert encode_reply("r", 1, -2) == b"r,1,-2\r\n"
    assert encode_reply("n", *range(12)) == b"n,0,1,2,3,4,5,6,7,8,9,10,11\r\n"
    assert encode_reply("g", 33, 1000, 0, 1000, 2000) == b"g,33,1000,0,1000,2000\r\n"
    assert encode_reply("b", 0x42) == b"b,E,2\r\n"
    assert encode_reply("y", 2, 250, 0) == b"y,2,250,0\r\n"
    assert encode_stream("o", 5120, 1621, 1623, 295, 295) == b"@o,5120,1621,1623,295,295\r\n"
    assert encode_error() == b"$\r\n"
    assert encode_error("bad_args") == b"$,bad_args\r\n"
    assert encode_error("Bad, Args!\n") == b"$,bad__args__\r\n"
    with pytest.raises(ProtocolError):
        encode_reply("r", 1)
    with pytest.raises(ProtocolError):
        encode_reply("r", 1, True)
    with pytest.raises(ProtocolError):
        encode_reply("b", 256)
    with pytest.raises(ProtocolError):
        encode_reply("h", 1, 2)  # revision 1's encoder reply: only with dialect="rev1"


# -- parsing replies ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "line,expect,values",
    [
        (b"d\n", "d", ()),
        (b"d\r\n", "D", ()),
        (b"e,295,-295\r\n", "e", (295, -295)),
        (b"r,+12,-0\r\n", "R", (12, 0)),
        (b"r,2147483647,-2147483648", "r", (INT32_MAX, INT32_MIN)),
        (b"n,0,1,2,3,4,5,6,1023,900,900,900,900\r\n", "n", (0, 1, 2, 3, 4, 5, 6, 1023, 900, 900, 900, 900)),
        (b"g,33,1000,0,1000,2000\r\n", "G", (33, 1000, 0, 1000, 2000)),
        (b"v,7400\r\n", "v", (7400,)),
        (b"b,E,2\r\n", "b", (0x42,)),
        (b"b,A,0\r\n", "B", (0,)),
        (b"i\r\n", "I", ()),
        (b"q\r\n", "Q", ()),
        (b"w,10,20,100\r\n", "W", (10, 20, 100)),
        (b"y,2,250,-1\r\n", "Y", (2, 250, -1)),
    ],
)
def test_parse_reply_valid(line, expect, values):
    assert parse_reply(line, expect) == values


@pytest.mark.parametrize(
    "line",
    [
        b"",
        b"\n",
        b"\r\n",
        b"r\n",  # truncated
        b"r,\n",
        b"r,1\n",  # missing field
        b"r,1,2,3\n",  # extra field
        b"r,1,2,\n",
        b"r,,2\n",
        b"e,1,2\n",  # wrong letter
        b"h,1,2\n",  # revision 1's encoder reply
        b"R,1,2\n",  # upper case is a command, not a reply
        b"@o,1,2,3,4,5\r\n",  # a stream line is no reply
        b"r,1.5,2\n",
        b"r,0x10,2\n",
        b"r,1e3,2\n",
        b"r, 1,2\n",
        b"r 1 2\n",
        b"r1,2\n",
        b"r;1;2\n",
        b"r,--1,2\n",
        b"r,+,2\n",
        b"r,2147483648,0\n",  # out of int32
        b"r,-2147483649,0\n",
        b"r,99999999999999999999,0\n",
        b"r,1,2\nr,1,2\n",  # two lines
        b"r,1\r,2\n",
        b"r,\xd9\xa3,1\n",  # Arabic-Indic digit, UTF-8
        b"r,\xff,1\n",
        b"\xff\xfe\n",
        b"\x00\n",
        b"r," + b"1" * MAX_LINE + b"\n",  # oversized
        b"," * (MAX_LINE + 1),
    ],
)
def test_parse_reply_rejects(line):
    with pytest.raises(ProtocolError):
        parse_reply(line, "r")


@pytest.mark.parametrize("line", [b"b,1,66\n", b"b,E\n", b"b,e,2\n", b"b,EE,2\n", b"b,E,16\n", b"b,Z,1\n"])
def test_parse_revision_rejects(line):
    with pytest.raises(ProtocolError):
        parse_reply(line, "b")


def test_parse_reply_agent_error():
    with pytest.raises(AgentError) as err:
        parse_reply(b"$,bad_args\r\n", "d")
    assert err.value.reason == "bad_args"
    with pytest.raises(AgentError) as err:
        parse_reply(b"$\r\n", "r")  # the stock server's only error
    assert err.value.reason == "error"


def test_parse_hello_and_stream():
    assert parse_hello(b"y,2,250,0\r\n") == (2, 250, 0)
    for bad in (b"y,2,250,5\r\n", b"y,2,-1,0\r\n", b"y,2,250\r\n", b"$\r\n"):
        with pytest.raises(ProtocolError):
            parse_hello(bad)
    assert parse_stream(b"@o,5120,1621,1623,295,295\r\n") == ("o", 5120, (1621, 1623, 295, 295))
    assert parse_stream(b"@g,10,1,2,3,4,5\r\n") == ("g", 10, (1, 2, 3, 4, 5))
    assert parse_stream(encode_stream("n", 7, *range(12))) == ("n", 7, tuple(range(12)))
    for bad in (b"@o,1,2\r\n", b"@x,1\r\n", b"o,1,2,3,4,5\r\n", b"@\r\n", b"@oo,1,2,3,4,5\r\n"):
        with pytest.raises(ProtocolError):
            parse_stream(bad)


def test_parse_reply_non_bytes_and_bad_expect():
    with pytest.raises(ProtocolError):
        parse_reply("r,1,2\n", "r")  # type: ignore[arg-type]
    with pytest.raises(ProtocolError):
        parse_reply(None, "r")  # type: ignore[arg-type]
    with pytest.raises(ProtocolError):
        parse_reply(b"x\n", "x")


def _counts(letter):
    n = ARG_COUNTS[letter]
    return n if isinstance(n, tuple) else (n,)


def test_roundtrip_replies_and_commands():
    for letter, n in REPLY_COUNTS.items():
        values = (0x42,) if letter == "b" else tuple(range(-n, 0))
        assert parse_reply(encode_reply(letter, *values), letter) == values
    for letter in ARG_COUNTS:
        for n in _counts(letter):
            args = tuple(range(1, n + 1))
            assert parse_command(encode_command(letter, *args)) == (letter, args)


# -- parsing commands (agent side) ----------------------------------------------------------
def test_parse_command_valid():
    assert parse_command(b"D,295,-295\n") == ("D", (295, -295))
    assert parse_command(b"E\r\n") == ("E", ())
    assert parse_command(b"R") == ("R", ())
    assert parse_command(b"Q,0,0\n") == ("Q", (0, 0))
    assert parse_command(b"N\n") == ("N", ())
    assert parse_command(b"G\n") == ("G", ())
    assert parse_command(b"V,5\n") == ("V", (5,))
    assert parse_command(b"B\n") == ("B", ())
    assert parse_command(b"Y\n") == ("Y", ())
    assert parse_command(b"R\n", "kh4server") == ("R", ())


@pytest.mark.parametrize(
    "line,reason,dialect",
    [
        (b"X\n", "unsupported", "agent"),
        (b"H\n", "unsupported", "agent"),  # stock PID configuration (revision 1's encoders)
        (b"d,1,2\n", "unknown_command", "agent"),
        (b"D,1\n", "bad_args", "agent"),
        (b"D,1,2,3\n", "bad_args", "agent"),
        (b"D,a,b\n", "bad_args", "agent"),
        (b"E,1\n", "bad_args", "agent"),
        (b"V\n", "bad_args", "agent"),
        (b"W,1,2\n", "bad_args", "agent"),
        (b"D,1.0,2\n", "bad_args", "agent"),
        (b"\n", "empty_line", "agent"),
        (b"D," + b"1" * 200 + b"\n", "line_too_long", "agent"),
        (b"Y\n", "unknown_command", "kh4server"),  # the stock server has no extensions
        (b"C\n", "unknown_command", "kh4server"),
        (b"Q,0,0\n", "unknown_command", "kh4server"),
    ],
)
def test_parse_command_rejects(line, reason, dialect):
    with pytest.raises(ProtocolError) as err:
        parse_command(line, dialect)
    assert error_reason(err.value) == reason


# -- revision 1 -----------------------------------------------------------------------------
def test_revision1_encoding_and_parsing():
    """docs/agent-protocol.md "Revision 1": H encoders, G,l,r sets them, N 8 values, V three
    fields, B protocol and firmware, z,<reason> errors, LF endings."""
    assert encode_command("H", dialect="rev1") == b"H\n"
    assert encode_set_counters(5, -5, dialect="rev1") == b"G,5,-5\n"
    assert encode_reply("h", 10, -12, dialect="rev1") == b"h,10,-12\n"
    assert encode_reply("b", 1, 66, dialect="rev1") == b"b,1,66\n"
    assert encode_reply("v", 7610, 87, 0, dialect="rev1") == b"v,7610,87,0\n"
    assert encode_error("not_owner", "rev1") == b"z,not_owner\n"
    assert parse_reply(b"h,1473,1475\n", "H", "rev1") == (1473, 1475)
    assert parse_reply(b"b,1,-1\n", "b", "rev1") == (1, -1)  # -1: no motor board
    assert parse_reply(b"n,0,0,3,120,2,0,0,0\n", "n", "rev1") == (0, 0, 3, 120, 2, 0, 0, 0)
    with pytest.raises(AgentError) as err:
        parse_reply(b"z,not_owner\n", "d", "rev1")
    assert err.value.reason == "not_owner"
    for line, expect in ((b"b,E,2\r\n", "b"), (b"n,1,2,3,4,5,6,7,8,9,10,11,12\r\n", "n"), (b"$\r\n", "d")):
        with pytest.raises(ProtocolError):  # revision 2 / stock replies are not revision 1's
            parse_reply(line, expect, "rev1")
    with pytest.raises(ProtocolError):
        parse_reply(b"r,1,2\r\n", "r", "rev1")
    with pytest.raises(ProtocolError):
        encode_command("R", dialect="rev1")
    assert parse_command(b"G,0,0\r\n", "rev1") == ("G", (0, 0))
    assert parse_command(b"H\n", "rev1") == ("H", ())
    for line, reason in ((b"R\n", "unknown_command"), (b"Y\n", "unknown_command"), (b"X\n", "unknown_command"),
                         (b"W,1\n", "unknown_command"), (b"G\n", "bad_args"), (b"V,0\n", "bad_args"),
                         (b"\n", "bad_args"), (b"D," + b"1" * 200 + b"\n", "line_too_long")):
        with pytest.raises(ProtocolError) as err:
            parse_command(line, "rev1")
        assert error_reason(err.value, "rev1") == reason, line
    with pytest.raises(ProtocolError, match="unknown dialect"):
        parse_command(b"E\n", "rev3")


@FUZZ
@given(st.binary(max_size=200), st.sampled_from(sorted(REV1_REPLY_COUNTS)))
def test_fuzz_revision1_parsers_arbitrary_bytes(data, letter):
    result = _only_protocol_errors(parse_reply, data, letter, "rev1")
    if result is not None:
        assert len(result) == REV1_REPLY_COUNTS[letter]
    result = _only_protocol_errors(parse_command, data, "rev1")
    if result is not None:
        assert result[0] in REV1_ARG_COUNTS and len(result[1]) == REV1_ARG_COUNTS[result[0]]


# -- framing --------------------------------------------------------------------------------
def test_line_assembler_splits_and_joins_chunks():
    a = LineAssembler()
    assert a.feed(b"r,1") == []
    assert a.pending == 3
    assert a.feed(b",2\r\nd\ne") == [b"r,1,2\r\n", b"d\n"]
    assert a.feed(b",1,2\n") == [b"e,1,2\n"]
    assert a.pending == 0


def test_line_assembler_ends_lines_on_cr_on_the_agent_side():
    a = LineAssembler(cr_ends=True)
    assert a.feed(b"R\rE\r\nD,1,2\n") == [b"R\r", b"E\r\n", b"D,1,2\n"]
    assert a.feed(b"B\r") == [b"B\r"]
    assert a.feed(b"\nN\n") == [b"N\n"]  # the \n after a \r that ended a chunk: same line


def test_line_assembler_drops_oversized_lines_and_resyncs():
    a = LineAssembler(max_line=16)
    out = a.feed(b"x" * 40)
    assert len(out) == 1 and isinstance(out[0], ProtocolError)
    assert error_reason(out[0]) == "line_too_long"
    assert a.feed(b"yyyy") == []  # still the same long line
    assert a.feed(b"yy\nd\n") == [b"d\n"]
    out = a.feed(b"z" * 16 + b"\nd\n")  # 17 bytes with the newline: too long
    assert isinstance(out[0], ProtocolError) and out[1:] == [b"d\n"]
    assert a.feed(b"z" * 15 + b"\n") == [b"z" * 15 + b"\n"]  # exactly the limit


# -- fuzzing: only ProtocolError, whatever the bytes ----------------------------------------
_REPLY_LETTERS = sorted(REPLY_COUNTS)


def _only_protocol_errors(fn, *args):
    try:
        return fn(*args)
    except ProtocolError:
        return None


@FUZZ
@given(st.binary(max_size=300), st.sampled_from(_REPLY_LETTERS))
def test_fuzz_parse_reply_arbitrary_bytes(data, letter):
    result = _only_protocol_errors(parse_reply, data, letter)
    if result is not None:
        assert len(result) == REPLY_COUNTS[letter]
        assert all(isinstance(v, int) and INT32_MIN <= v <= INT32_MAX for v in result)
        if letter == "b":
            assert 0 <= result[0] <= 255


@FUZZ
@given(st.binary(max_size=300))
def test_fuzz_parse_command_arbitrary_bytes(data):
    result = _only_protocol_errors(parse_command, data)
    if result is not None:
        letter, args = result
        assert letter in ARG_COUNTS and len(args) in _counts(letter)


_int32 = st.integers(min_value=INT32_MIN, max_value=INT32_MAX)


@st.composite
def _reply_lines(draw):
    letter = draw(st.sampled_from(_REPLY_LETTERS))
    if letter == "b":
        values = [draw(st.integers(min_value=0, max_value=255))]
    else:
        values = draw(st.lists(_int32, min_size=REPLY_COUNTS[letter], max_size=REPLY_COUNTS[letter]))
    return letter, values, encode_reply(letter, *values)


@FUZZ
@given(_reply_lines(), st.data())
def test_fuzz_truncated_and_mangled_replies(reply, data):
    letter, values, line = reply
    assert parse_reply(line, letter) == tuple(values)
    cut = data.draw(st.integers(min_value=0, max_value=len(line) - 1))
    truncated = line[:cut]
    got = _only_protocol_errors(parse_reply, truncated, letter)
    # a truncated line either fails or (cut inside the last number) parses to other values
    if got is not None:
        assert len(got) == REPLY_COUNTS[letter]
    pos = data.draw(st.integers(min_value=0, max_value=len(line) - 1))
    byte = data.draw(st.integers(min_value=0, max_value=255))
    mangled = line[:pos] + bytes([byte]) + line[pos + 1:]
    _only_protocol_errors(parse_reply, mangled, letter)
    oversized = line[:-2] + b"0" * data.draw(st.integers(min_value=MAX_LINE, max_value=4 * MAX_LINE)) + b"\n"
    with pytest.raises(ProtocolError):
        parse_reply(oversized, letter)


@FUZZ
@given(st.lists(st.binary(max_size=200), max_size=8))
def test_fuzz_line_assembler(chunks):
    a = LineAssembler()
    for chunk in chunks:
        for item in a.feed(chunk):
            if isinstance(item, ProtocolError):
                continue
            assert item.endswith(b"\n") and len(item) <= MAX_LINE
            _only_protocol_errors(parse_command, item)
            _only_protocol_errors(parse_reply, item, "r")
    assert a.pending <= MAX_LINE
