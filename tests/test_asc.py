"""candiag's .asc reader against python-can's ASCReader, frame by frame:
files written by python-can's ASCWriter (as written, in base dec, with
relative timestamps, with CRLF line ends), the real files from python-can's
tests, and every line of a mutated file one by one (a line python-can's
reader fails on is one skipped and counted; the fast path reads a line as
the general one does); what a bad line reads as."""

from __future__ import annotations

import io
import random
import re
from pathlib import Path

import can
import pytest

from candiag.buslog import MAX_LINE
from candiag.buslog.asc import _CLASSIC, _FD, ASCReader
from candiag.buslog.frame import as_error_frame
from candiag.replay import read_log

from .test_blf import T0, fields, variety

DATA = Path(__file__).parent / "data"
HEADER = "date Sam Sep 30 15:06:13.191 2017\nbase hex  timestamps absolute\ninternal events logged\n"
REAL = ["issue_1256.asc", "issue_1299.asc", "logfile.asc", "logfile_can_fd.asc", "logfile_errorframes.asc",
        "test_CanErrorFrames.asc", "test_CanFdMessage64.asc", "test_CanFdRemoteMessage.asc",
        "test_CanMessage.asc", "test_CanRemoteMessage.asc"]


def ours(data: bytes) -> tuple[list, list, ASCReader]:
    bad: list = []
    reader = ASCReader(io.BytesIO(data), lambda *a: bad.append(a))
    return list(reader), bad, reader


def theirs(text: str) -> list:
    """python-can's frames, SocketCAN's error flag in an id taken as every
    reader of candiag takes it."""
    return [as_error_frame(msg) for msg in can.ASCReader(io.StringIO(text))]


def assert_same_frames(text: str) -> list:
    got, bad, _ = ours(text.encode("latin-1"))
    expected = theirs(text)
    assert bad == []
    assert len(got) == len(expected) > 0
    for i, (a, b) in enumerate(zip(got, expected)):
        assert fields(a) == fields(b), (i, a, b)
    return got


def written(messages) -> str:
    out = io.StringIO()
    writer = can.ASCWriter(out)
    for msg in messages:
        writer.on_message_received(msg)
    text = out.getvalue()
    writer.stop()
    return text + "End TriggerBlock\n"


def flagged_error(t: float, cls: int, data: bytes) -> str:
    """An error frame with its class: a frame line with SocketCAN's flag in its id."""
    return f"{t:.6f} 1  {0x20000000 | cls:X}x       Rx   d {len(data)} {data.hex(' ').upper()}\n"


def to_dec(line: str) -> str:
    """A classic frame line (data or remote) of python-can's writer in base dec."""
    words = line.split()
    if len(words) < 6 or words[3] not in ("Rx", "Tx"):
        return line
    ident = words[2]
    ident = f"{int(ident[:-1], 16)}x" if ident.endswith("x") else str(int(ident, 16))
    data = [str(int(b, 16)) for b in words[6:]]
    return " ".join(words[:2] + [ident] + words[3:5] + [str(int(words[5], 16))] + data) + "\n"


# -- files written by python-can --------------------------------------------------------
def test_frames_read_as_python_can_reads_them():
    """11- and 29-bit ids, remote frames with and without a DLC, ErrorFrame
    lines, CAN FD with and without BRS/ESI up to 64 bytes, frames sent, two
    channels, DLC 0; and error frames with their class (flagged ids)."""
    text = written(variety())
    lines = text.splitlines(keepends=True)
    text = "".join(lines[:10] + [flagged_error(0.5, 0x004, bytes([0, 0x20, 0, 0, 0, 0, 0x81, 0x7F])),
                                 flagged_error(0.6, 0x040, bytes(8))] + lines[10:])
    got = assert_same_frames(text)
    kinds = {(f.is_remote_frame, f.is_error_frame, f.is_fd, f.is_extended_id) for f in got}
    assert len(kinds) >= 6 and {f.is_rx for f in got} == {True, False} and {f.channel for f in got} == {0, 1}
    assert {f.dlc for f in got if f.is_fd} >= {12, 64} and {f.dlc for f in got if f.is_remote_frame} == {0, 3}
    errors = [(f.arbitration_id, f.data) for f in got if f.is_error_frame and f.data]
    assert errors == [(0x004, bytes([0, 0x20, 0, 0, 0, 0, 0x81, 0x7F])), (0x040, bytes(8))]


def test_base_dec_relative_timestamps_and_crlf_read_as_python_can_reads_them():
    text = written([msg for msg in variety(900) if not msg.is_fd])  # FD data in dec: python-can reads none
    dec = text.replace("base hex", "base dec")
    dec = "".join(to_dec(line) for line in dec.splitlines(keepends=True))
    assert " 291  Rx d " in dec or " 291 Rx d " in dec  # 0x123 as 291
    got = assert_same_frames(dec)
    assert [f.arbitration_id for f in got[:2]] == [0x123, 0x1ABCDEF1]
    assert_same_frames(text.replace("timestamps absolute", "timestamps relative"))
    assert_same_frames(text.replace("\n", "\r\n"))


def test_the_real_asc_files_read_as_python_can_reads_them():
    """Vector's files from python-can's tests and a user's recording:
    statistics, chip states and J1939TP lines (their times only), symbolic
    names, a DLC of 13 on classic CAN, CAN FD error and remote frames."""
    for name in REAL:
        text = (DATA / name).read_text(encoding="latin-1")
        got = assert_same_frames(text)
        stamps = [float(m[1]) for m in re.finditer(r"^\s*(\d+\.\d+)\s", text, re.M)]
        _, _, reader = ours(text.encode("latin-1"))
        assert reader.end == max(stamps), name  # the last timestamped line: a frame or any other event
        assert reader.lines == text.count("\n"), name
    assert len(ours((DATA / "issue_1256.asc").read_bytes())[0]) == 1457


# -- line by line ------------------------------------------------------------------------
WORDS = ["Rx", "Tx", "rx", "d", "r", "D", "8", "F", "0", "x", "1G3", "FFx", "ErrorFrame", "CANFD", "100",
         "20000040x", "-1", "+5", "0x1F", "1_2", "123456789", "1.5", "1e3", "AB", "ABC", "2", "²", "é",
         "Length", "=", "1", "12x", "0700"]
SEPARATORS = [" ", "  ", "\t", "\xa0", "\x1c", "\x85", "\r"]


def mutated(rng: random.Random, line: str) -> str:
    words = line.split()
    for _ in range(rng.randint(1, 3)):
        what = rng.random()
        at = rng.randrange(min(len(words), 10) + 1)  # mostly where a frame's fields are
        if what < 0.35 and words:
            words[min(at, len(words) - 1)] = rng.choice(WORDS)
        elif what < 0.45 and words:
            words.insert(at, words[min(at, len(words) - 1)])  # a field twice
        elif what < 0.6:
            words.insert(at, rng.choice(WORDS))
        elif what < 0.8 and len(words) > 1:
            del words[min(at, len(words) - 1)]
        elif words:
            i = min(at, len(words) - 1)
            words[i] = words[i][: rng.randint(0, 3)]
    out = ""
    for word in words:
        out += word + (rng.choice(SEPARATORS) if rng.random() < 0.15 else " ")
    return (" " * rng.randint(0, 3)) + out.rstrip(" ")


def test_every_line_reads_as_python_can_reads_it_or_is_skipped_where_it_fails():
    """Each of 10,000 mutated frame lines alone after a header: where
    python-can's reader raises, the line is told to ``bad`` and gives no
    frame; where it reads a frame, ours is the same; where it reads none,
    ours reads none. The general path reads each line as the iteration
    (its fast path first) does."""
    rng = random.Random(13)
    sources = [line for line in written(variety(200)).splitlines()
               if line[:1] == " " and "measurement" not in line]
    sources += [line for name in REAL[1:] for line in (DATA / name).read_text(encoding="latin-1").splitlines()
                if re.match(r"\s*\d+\.\d+\s", line)]
    outcomes = {"frame": 0, "bad": 0, "none": 0, "fast": 0, "fast_fd": 0}
    for case in range(10_000):
        line = mutated(rng, rng.choice(sources))
        try:
            expected: list | None = theirs(HEADER + line + "\n")
        except (ValueError, IndexError, TypeError, OverflowError):
            expected = None
        got, bad, reader = ours((HEADER + line + "\n").encode("latin-1"))
        general = ASCReader(io.BytesIO(b""), lambda *a: None)._line(4, line)
        if expected is None:
            assert got == [] and len(bad) == 1 and bad[0][0] == 4, (case, line)
            outcomes["bad"] += 1
        elif expected:
            assert bad == [] and [fields(f) for f in got] == [fields(m) for m in expected], (case, line)
            outcomes["frame"] += 1
        else:
            assert got == [], (case, line)
            outcomes["none"] += 1
        assert (fields(got[0]) if got else None) == (fields(general) if general else None), (case, line)
        outcomes["fast"] += _CLASSIC.match(line) is not None
        outcomes["fast_fd"] += _FD.match(line) is not None
    assert min(outcomes.values()) > 100, outcomes


# -- what is not read ----------------------------------------------------------------------
def test_bad_and_overlong_lines_are_told_with_their_numbers_and_the_rest_read():
    text = written(variety(50))
    lines = text.splitlines()
    broken = ["   1.000000 1  1G3             Rx   d 8 00 00 00 00 00 00 00 00",
              "   1.000100 1  123             Rx   d",
              "   1.000200 1  123             Rx   d 8 00 01 02 03 04 05 06 0700",
              "   1.000300 1  " + "1" * (MAX_LINE + 10) + " Rx d 0",
              "garbage in the middle"]
    got, bad, reader = ours("\n".join(lines[:20] + broken + lines[20:]).encode("latin-1"))
    assert [(b[0], b[2]) for b in bad] == [
        (21, "ValueError: invalid literal for int() with base 16: '1G3'"),
        (22, "ValueError: not enough values to unpack (expected 2, got 1)"),
        (23, "ValueError: byte must be in range(0, 256)"),
        (24, f"longer than {MAX_LINE} characters"), (25, "not an ASC line")]
    assert len(got) == len(theirs(text)) and reader.lines == len(lines) + len(broken)
    assert reader.end == pytest.approx(1.0002)  # a broken frame line's time counts, the overlong one's not


def test_replay_of_an_asc_reads_it_through_buslog(tmp_path):
    path = tmp_path / "bus.asc"
    messages = variety(300)
    path.write_text(written(messages))
    log = read_log(str(path))
    frames = list(log)
    assert len(frames) == 300 and log.skipped == 0 and log.error is None
    assert log.end == pytest.approx(messages[-1].timestamp - T0, abs=1e-6)
    assert log.end_from == "the last line of the .asc"
