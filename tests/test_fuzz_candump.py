"""Fuzzing candump import: lines no one chose, and logs with bad lines among good ones.

Properties: parse_line returns a frame whose CAN ID fits its kind (11 or 29
bits), whose time is a finite number and whose data fits CAN FD (64 bytes),
or raises ValueError saying why (remote and error frames are reported as
such); read_candump raises only CandumpError, naming the file and line;
format_line and parse_line round-trip every frame.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, strategies as st

from hicdev.recording.candump import CandumpError, format_line, parse_line, read_candump

HEX = "0123456789abcdefABCDEF"
hexish = st.text(alphabet=HEX + "#.Rr-+_x ", max_size=24)
stamps = st.one_of(st.floats(min_value=0, max_value=1e9).map(lambda t: f"{t:.6f}"),
                   st.sampled_from(["nan", "inf", "-1.5", "1e400", "", "1_000.5", "0x10"]), st.text(max_size=6))
ids = st.one_of(st.text(alphabet=HEX, min_size=1, max_size=9), st.sampled_from(["-12", "+12", "0x1", "1_2", " 12",
                                                                                "-0000001", "+1FFFFFF", "٢٣٤"]))
lines = st.one_of(
    st.text(max_size=60),
    st.builds(lambda t, i, p: f"({t}) can0 {i}#{p}", stamps, ids, hexish),
    st.builds(lambda t, i, n, bs: f"({t}) can0 {i} [{n}] {' '.join(bs)}", stamps, ids,
              st.one_of(st.integers(0, 70).map(str), st.text(max_size=3)),
              st.lists(st.text(alphabet=HEX + "x-", min_size=1, max_size=3), max_size=10)),
)


# Lines the fuzzing found accepted with a negative or out-of-format ID, a time that is no finite
# number, or a data byte with a sign (regression cases; each raised nothing before the fix).
FOUND = ["(1.0) can0 -12#00", "(1.0) can0 -12 [1] 00", "(1.0) can0 +12#00", "(1.0) can0 1_2#00",
         "(1.0) can0 \u0662\u0663\u0664#00", "(nan) can0 123#00", "(inf) can0 123#", "(1.0) can0 123 [1] +1",
         "(1.0) can0 123 [\u00b2] 00"]


@pytest.mark.parametrize("line", FOUND)
def test_found_by_fuzzing_each_is_refused_with_a_reason(line):
    with pytest.raises(ValueError, match="not hex|not a finite number|not of the form"):
        parse_line(line)


def test_a_remote_frame_is_a_value_error_as_documented():
    with pytest.raises(ValueError, match="remote frame"):
        parse_line("(1.0) can0 123#R")


@given(line=lines)
def test_parse_line_gives_a_valid_frame_or_a_value_error(line):
    try:
        f = parse_line(line)
    except ValueError as exc:
        assert str(exc) and "\n" not in str(exc)
        return
    assert math.isfinite(f.t), f
    assert 0 <= f.arb_id <= (0x1FFFFFFF if f.is_extended else 0x7FF), f
    assert len(f.data) <= 64


@given(good=st.lists(st.tuples(st.floats(0, 1e6), st.integers(0, 0x7FF), st.binary(max_size=8)), max_size=5),
       bad=lines, at=st.integers(0, 5))
def test_read_candump_raises_only_candump_error(tmp_path_factory, good, bad, at):
    rows = [format_line(t, i, d) for t, i, d in good]
    rows.insert(at % (len(rows) + 1), bad.replace("\n", " ").replace("\r", " "))
    path = tmp_path_factory.getbasetemp() / "fuzz.log"
    path.write_text("\n".join(rows) + "\n")
    try:
        frames = read_candump(path, skip_special=True)
    except CandumpError as exc:
        assert str(path) in str(exc) and "line" in str(exc)
        return
    assert len(frames) >= len(good)


@given(t=st.floats(0, 1e6), arb=st.integers(0, 0x1FFFFFFF), data=st.binary(max_size=64))
def test_format_and_parse_round_trip(t, arb, data):
    f = parse_line(format_line(t, arb, data))
    assert (f.arb_id, f.data, f.is_extended) == (arb, data, arb > 0x7FF)
    assert abs(f.t - round(t * 1e6) / 1e6) < 1e-6 * max(1.0, t) or abs(f.t - t) <= 1e-6
