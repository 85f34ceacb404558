"""Vector's ASC format, read line by line by a reader of our own.
python-can's ``can/io/asc.py`` is the reference: a line reads as the frame
its ``ASCReader`` makes of it (the same timestamps, channels, ids, DLCs,
data and flags), as :class:`~.frame.Frame` (no ``can.Message`` a line)::

    date Sam Sep 30 15:06:13.191 2017                          header lines
    base hex  timestamps absolute                              (base dec: ids, DLCs, data)
    Begin Triggerblock Sam Sep 30 15:06:13.191 2017
       3.098426 1  18EBFF00x       Rx   d 8 01 A0 0F A6 60 3B D1 40   29-bit id
       2.584921 4  300             Tx   r 8                      remote frame
       2.501000 1  ErrorFrame                                    error frame
       0.045522 CANFD   1 Rx  7d  Name  1 0 8  8 01 1b ...        CAN FD: BRS ESI DLC length data
      17.876707 CAN 1 Status:chip status error passive          other events: their time only
    End TriggerBlock

- Timestamps are the lines' own (the seconds since the measurement's
  start, as python-can reads them by default: neither the date nor the
  trigger block's start is added).
- A frame line whose id carries SocketCAN's CAN_ERR_FLAG is an error frame,
  its class bits the id and its data kept (an ``ErrorFrame`` line has
  neither: class 0, no data).
- A line that cannot be read (python-can's reader would raise on it, or
  it is no ASC line at all, or longer than :data:`~.lines.MAX_LINE`) is
  told to ``bad`` with its number and skipped.
- The last timestamped line's time, a frame's or any other event's, is
  the recording's end (:attr:`ASCReader.end`).

The usual data frame line (classic: a hex id, ``Rx``/``Tx``, ``d``, a DLC
0..8 and as many two-digit bytes, spaces between; CAN FD likewise) is read
by one regular expression; every other line by the general path,
python-can's steps one by one.
"""

from __future__ import annotations

import re
from typing import BinaryIO, Callable, Iterator

from can.io.asc import ASC_MESSAGE_REGEX, ASC_TRIGGER_REGEX
from can.util import dlc2len

from .frame import Frame, as_error_frame
from .lines import MAX_LINE, OVERLONG, numbered_lines

_TIMESTAMPED = re.compile(r"\d+\.\d+\s")
#: first words of the header and block lines, which carry no event
_KEYWORDS = frozenset(("date", "base", "internal", "no", "begin", "end"))
#: a classic data frame that python-can's general steps read the same way
#: (every group is a whole word: see the tests' line-by-line comparison)
_CLASSIC = re.compile(r"\s*(\d+\.\d+) +(\d+) +([0-9A-Za-z]{1,9}) +([RT]x) +d +([0-8])(?!\S)"
                      r"((?: [0-9A-Fa-f]{2}(?!\S))*)", re.ASCII)
#: a CAN FD data frame likewise (a symbolic name, if any, not all digits; BRS, ESI, DLC, length)
_FD = re.compile(r"\s*(\d+\.\d+) +CANFD +(\d+) +([RT]x) +([0-9A-Za-z]{1,9}) +(?:[A-Za-z_][0-9A-Za-z_]* +)?"
                 r"([01]) +([01]) +[0-9A-Fa-f] +(\d{1,2})(?!\S)((?: [0-9A-Fa-f]{2}(?!\S))*)", re.ASCII)
_BAD_STEP = (ValueError, IndexError, TypeError, OverflowError)


class ASCReader:
    """The frames of an ASC stream, in file order; ``bad(line, text,
    reason)`` is told of each line that is not read; ``lines`` counts the
    lines read, ``end`` is the timestamp of the last timestamped line."""

    def __init__(self, raw: BinaryIO, bad: Callable[[int, str, str], None]) -> None:
        self._raw = raw
        self._bad = bad
        self.base = 16
        self.end: float | None = None
        self.lines = 0

    def __iter__(self) -> Iterator[Frame]:
        fast, general = self._fast, self._line
        for number, text in numbered_lines(self._raw):
            self.lines = number
            frame = fast(number, text) if text is not OVERLONG and self.base == 16 else None
            if frame is None:
                frame = general(number, text)
            if frame is not None:
                yield frame

    def _fast(self, number: int, text: str) -> Frame | None:
        """The frame of a usual data frame line, classic or CAN FD, as the
        general path reads it; None for any other line (the general path's)."""
        match = _CLASSIC.match(text)
        if match is not None:
            stamp, channel, ident, direction, dlc, data = match.groups()
            size = int(dlc)
            fd = False
        else:
            match = _FD.match(text)
            if match is None:
                return None
            stamp, channel, direction, ident, brs, esi, data_length, data = match.groups()
            size = int(data_length)
            fd = True
            if not size:
                return None  # a remote frame
        if len(data) < 3 * size:
            return None  # fewer bytes than the line's length
        extended = ident[-1] in "xX"
        try:
            can_id = int(ident[:-1] if extended else ident, 16)
        except ValueError:
            return None  # not hex ("x", "1G3"): the general path says so
        timestamp = float(stamp)
        end = self.end
        if end is None or timestamp > end:
            self.end = timestamp
        payload = bytes.fromhex(data[:3 * size])
        if fd:
            frame = Frame(timestamp, can_id, extended, payload, size, int(channel) - 1, number, is_fd=True,
                          bitrate_switch=brs == "1", error_state_indicator=esi == "1")
        else:
            frame = Frame(timestamp, can_id, extended, payload, size, int(channel) - 1, number)
        if direction == "Tx":
            frame.is_rx = False
        return as_error_frame(frame)

    # -- the general path: python-can's steps ---------------------------------------
    def _line(self, number: int, raw: str | None) -> Frame | None:
        """The frame of any line (None for none), ``end`` moved on; a line
        not read is told to ``bad``."""
        if raw is OVERLONG:
            self._bad(number, "", f"longer than {MAX_LINE} characters")
            return None
        text = raw.strip()
        if not text or ASC_TRIGGER_REGEX.match(text):
            return None  # relative timestamps: the block's start time is not added
        if not _TIMESTAMPED.match(text):
            if not self._header(text):
                self._bad(number, text, "not an ASC line")
            return None
        try:
            stamp, channel, rest = text.split(None, 2)
            timestamp = float(stamp)
            self.end = timestamp if self.end is None else max(self.end, timestamp)
            if not ASC_MESSAGE_REGEX.match(text):
                return None  # another event (statistics, chip state, a comment): its time only
            if channel == "CANFD":
                frame = self._fd(rest, timestamp, number)
            else:
                frame = self._classic(rest, timestamp, int(channel) - 1, number)
        except _BAD_STEP as exc:
            self._bad(number, text, f"{type(exc).__name__}: {exc}")
            return None
        return as_error_frame(frame)

    def _header(self, text: str) -> bool:
        """Reads a header line (base, date); True if it was one."""
        lower = text.lower()
        if lower.startswith("base"):
            words = lower.split()
            if len(words) > 1 and words[1] in ("hex", "dec"):
                self.base = 16 if words[1] == "hex" else 10
            return True
        return lower.split(None, 1)[0] in _KEYWORDS or lower.startswith("//")

    def _can_id(self, text: str) -> tuple[int, bool]:
        if text[-1:].lower() == "x":
            return int(text[:-1], self.base), True
        return int(text, self.base), False

    def _data(self, text: str, size: int) -> bytes:
        data = bytearray()
        for byte in text.split()[:size]:
            data.append(int(byte, self.base))
        return bytes(data)

    def _classic(self, rest: str, timestamp: float, channel: int, number: int) -> Frame:
        if rest[0:10].lower() == "errorframe":
            return Frame(timestamp, 0, True, b"", 0, channel, number, is_error_frame=True)
        ident, direction, rest = rest.split(None, 2)
        can_id, extended = self._can_id(ident)
        if rest[0].lower() == "r":
            words = rest.split()
            dlc = int(words[1], self.base) if len(words) > 1 and words[1].isdigit() else 0
            frame = Frame(timestamp, can_id, extended, b"", dlc, channel, number, is_remote_frame=True)
        else:
            words = rest.split(None, 2)
            if len(words) < 2:
                raise ValueError(f"not enough values to unpack (expected 2, got {len(words)})")
            dlc = dlc2len(int(words[1], self.base))
            data = self._data(words[2], min(8, dlc)) if len(words) > 2 else b""
            frame = Frame(timestamp, can_id, extended, data, dlc, channel, number)
        frame.is_rx = direction == "Rx"
        return frame

    def _fd(self, rest: str, timestamp: float, number: int) -> Frame:
        channel_text, direction, rest = rest.split(None, 2)
        channel = int(channel_text) - 1
        if rest[:10].lower() == "errorframe":
            frame = Frame(timestamp, 0, True, b"", 0, channel, number, is_error_frame=True, is_fd=True)
        else:
            ident, name_or_brs, rest = rest.split(None, 2)
            if name_or_brs.isdigit():
                brs = name_or_brs
                esi, dlc_text, size_text, data = rest.split(None, 3)
            else:
                brs, esi, dlc_text, size_text, data = rest.split(None, 4)
            can_id, extended = self._can_id(ident)
            dlc = int(dlc_text, self.base)
            size = int(size_text)
            remote = size == 0
            if not remote:
                dlc2len(dlc)  # python-can's reader fails on a DLC below -16 here
            payload = b"" if remote else self._data(data, size)
            frame = Frame(timestamp, can_id, extended, payload, dlc if remote else size, channel, number,
                          is_remote_frame=remote, is_fd=True, bitrate_switch=brs == "1",
                          error_state_indicator=esi == "1")
        frame.is_rx = direction == "Rx"
        return frame
