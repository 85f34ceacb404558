"""candiag.buslog's pieces: bounded lines and the candump line parser."""

from __future__ import annotations

import io

import pytest

from candiag.buslog.candump import parse_line
from candiag.buslog.lines import CHUNK, MAX_LINE, OVERLONG, numbered_lines


def lines_of(data: bytes):
    return list(numbered_lines(io.BytesIO(data)))


def test_lines_across_chunk_boundaries_come_whole_and_numbered():
    data = b"".join(b"%d\n" % i for i in range(100_000))  # many chunks, lines cut at each
    got = lines_of(data)
    assert [text for _, text in got] == [str(i) for i in range(100_000)]
    assert [n for n, _ in got] == list(range(1, 100_001))
    assert lines_of(b"a\nb") == [(1, "a"), (2, "b")]  # no newline at the end
    assert lines_of(b"") == [] and lines_of(b"\r\n\n") == [(1, "\r"), (2, "")]


@pytest.mark.parametrize("size", [MAX_LINE + 1, CHUNK - 3, 3 * CHUNK + 7])
def test_an_overlong_line_is_one_line_whatever_its_size(size):
    data = b"a\n" + b"x" * size + b"\nc\n" + b"y" * size
    assert lines_of(data) == [(1, "a"), (2, OVERLONG), (3, "c"), (4, OVERLONG)]


def test_candump_forms():
    f = parse_line("(1.5) can0 123#DEADBEEF", 7)
    assert (f.timestamp, f.channel, f.arbitration_id, f.is_extended_id, f.data, f.dlc, f.line) == \
        (1.5, "can0", 0x123, False, bytes.fromhex("DEADBEEF"), 4, 7)
    f = parse_line("(1.5) can0 1ABCDEF0#R3 T", 1)
    assert f.is_remote_frame and f.is_extended_id and f.dlc == 3 and f.arbitration_id == 0x1ABCDEF0
    f = parse_line("(1.5) can0 123##5" + "11" * 12, 1)
    assert f.is_fd and f.bitrate_switch and not f.error_state_indicator and f.dlc == 12
    f = parse_line("(1.5) can0 20000244#0010000000001A2B", 1)
    assert f.is_error_frame and f.arbitration_id == 0x244 and f.data[1] == 0x10 and f.data[7] == 0x2B
    assert parse_line("   ", 1) is None
    for bad in ("(1.5) can0 800#00", "(1.5) can0 1_2#00", "(1.5) can0 123#R9", "(1.5) can0 123#0_F",
                "(1.5) can0 123#001", "(x) can0 123#00", "(1.5) can0 123", "(1.5) can0 5FFFFFFF#00"):
        with pytest.raises(ValueError):
            parse_line(bad, 1)
