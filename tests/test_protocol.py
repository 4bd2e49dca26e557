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
    AgentError,
    LineAssembler,
    ProtocolError,
    encode_command,
    encode_error,
    encode_reply,
    encode_set_counters,
    encode_set_speed,
    error_reason,
    mm_s_to_units,
    mm_to_pulses,
    parse_command,
    parse_reply,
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
    assert encode_command("H") == b"H\n"
    assert encode_command("E") == b"E\n"
    assert encode_set_counters() == b"G,0,0\n"
    assert encode_set_counters(-3, 7) == b"G,-3,7\n"
    with pytest.raises(ProtocolError):
        encode_command("X")
    with pytest.raises(ProtocolError):
        encode_command("D", 1)
    with pytest.raises(ProtocolError):
        encode_set_speed(math.nan, 0)
    with pytest.raises(ProtocolError):
        encode_set_counters(2**40, 0)


def test_encode_replies():
    assert encode_reply("d") == b"d\n"
    assert encode_reply("h", 1, -2) == b"h,1,-2\n"
    assert encode_reply("n", *range(8)) == b"n,0,1,2,3,4,5,6,7\n"
    assert encode_error("bad_args") == b"z,bad_args\n"
    assert encode_error("Bad, Args!\n") == b"z,bad__args__\n"
    with pytest.raises(ProtocolError):
        encode_reply("h", 1)
    with pytest.raises(ProtocolError):
        encode_reply("h", 1, True)


# -- parsing replies ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "line,expect,values",
    [
        (b"d\n", "d", ()),
        (b"d\r\n", "D", ()),
        (b"e,295,-295\n", "e", (295, -295)),
        (b"h,+12,-0\r\n", "H", (12, 0)),
        (b"h,2147483647,-2147483648", "h", (INT32_MAX, INT32_MIN)),
        (b"n,0,1,2,3,4,5,6,1023\n", "n", (0, 1, 2, 3, 4, 5, 6, 1023)),
        (b"v,7400,87,0\n", "v", (7400, 87, 0)),
        (b"b,1,-1\n", "b", (1, -1)),
        (b"g\n", "g", ()),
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
        b"h\n",  # truncated
        b"h,\n",
        b"h,1\n",  # missing field
        b"h,1,2,3\n",  # extra field
        b"h,1,2,\n",
        b"h,,2\n",
        b"e,1,2\n",  # wrong letter
        b"H,1,2\n",  # upper case is a command, not a reply
        b"h,1.5,2\n",
        b"h,0x10,2\n",
        b"h,1e3,2\n",
        b"h, 1,2\n",
        b"h 1 2\n",
        b"h1,2\n",
        b"h;1;2\n",
        b"h,--1,2\n",
        b"h,+,2\n",
        b"h,2147483648,0\n",  # out of int32
        b"h,-2147483649,0\n",
        b"h,99999999999999999999,0\n",
        b"h,1,2\nh,1,2\n",  # two lines
        b"h,1\r,2\n",
        b"h,\xd9\xa3,1\n",  # Arabic-Indic digit, UTF-8
        b"h,\xff,1\n",
        b"\xff\xfe\n",
        b"\x00\n",
        b"h," + b"1" * MAX_LINE + b"\n",  # oversized
        b"," * (MAX_LINE + 1),
    ],
)
def test_parse_reply_rejects(line):
    with pytest.raises(ProtocolError):
        parse_reply(line, "h")


def test_parse_reply_agent_error():
    with pytest.raises(AgentError) as err:
        parse_reply(b"z,bad_args\n", "d")
    assert err.value.reason == "bad_args"
    with pytest.raises(AgentError):
        parse_reply(b"z\n", "h")


def test_parse_reply_non_bytes_and_bad_expect():
    with pytest.raises(ProtocolError):
        parse_reply("h,1,2\n", "h")  # type: ignore[arg-type]
    with pytest.raises(ProtocolError):
        parse_reply(None, "h")  # type: ignore[arg-type]
    with pytest.raises(ProtocolError):
        parse_reply(b"x\n", "x")


def test_roundtrip_replies_and_commands():
    for letter, n in REPLY_COUNTS.items():
        values = tuple(range(-n, 0))
        assert parse_reply(encode_reply(letter, *values), letter) == values
    for letter, n in ARG_COUNTS.items():
        args = tuple(range(1, n + 1))
        assert parse_command(encode_command(letter, *args)) == (letter, args)


# -- parsing commands (agent side) ----------------------------------------------------------
def test_parse_command_valid():
    assert parse_command(b"D,295,-295\n") == ("D", (295, -295))
    assert parse_command(b"E\r\n") == ("E", ())
    assert parse_command(b"H") == ("H", ())
    assert parse_command(b"G,0,0\n") == ("G", (0, 0))
    assert parse_command(b"N\n") == ("N", ())
    assert parse_command(b"V\n") == ("V", ())
    assert parse_command(b"B\n") == ("B", ())


@pytest.mark.parametrize(
    "line,reason",
    [
        (b"X\n", "unknown_command"),
        (b"d,1,2\n", "unknown_command"),
        (b"D,1\n", "bad_args"),
        (b"D,1,2,3\n", "bad_args"),
        (b"D,a,b\n", "bad_args"),
        (b"E,1\n", "bad_args"),
        (b"D,1.0,2\n", "bad_args"),
        (b"\n", "bad_args"),
        (b"D," + b"1" * 200 + b"\n", "line_too_long"),
    ],
)
def test_parse_command_rejects(line, reason):
    with pytest.raises(ProtocolError) as err:
        parse_command(line)
    assert error_reason(err.value) == reason


# -- framing --------------------------------------------------------------------------------
def test_line_assembler_splits_and_joins_chunks():
    a = LineAssembler()
    assert a.feed(b"h,1") == []
    assert a.pending == 3
    assert a.feed(b",2\r\nd\ne") == [b"h,1,2\r\n", b"d\n"]
    assert a.feed(b",1,2\n") == [b"e,1,2\n"]
    assert a.pending == 0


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


@FUZZ
@given(st.binary(max_size=300))
def test_fuzz_parse_command_arbitrary_bytes(data):
    result = _only_protocol_errors(parse_command, data)
    if result is not None:
        letter, args = result
        assert letter in ARG_COUNTS and len(args) == ARG_COUNTS[letter]


_int32 = st.integers(min_value=INT32_MIN, max_value=INT32_MAX)


@st.composite
def _reply_lines(draw):
    letter = draw(st.sampled_from(_REPLY_LETTERS))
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
    oversized = line[:-1] + b"0" * data.draw(st.integers(min_value=MAX_LINE, max_value=4 * MAX_LINE)) + b"\n"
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
            _only_protocol_errors(parse_reply, item, "h")
    assert a.pending <= MAX_LINE
