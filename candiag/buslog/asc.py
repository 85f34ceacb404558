"""Vector's ASC format, read line by line with python-can's parsing of a
frame line (:class:`can.io.ASCReader`): a line that fails is skipped and
counted, not the end of the log; the last timestamped line (a frame or
any other event) is the recording's end."""

from __future__ import annotations

import re
from typing import Any, Callable, Iterator

from can.io.asc import ASC_MESSAGE_REGEX, ASC_TRIGGER_REGEX, ASCReader

from .frame import as_error_frame, from_message
from .lines import OVERLONG, numbered_lines

_TIMESTAMPED = re.compile(r"\d+\.\d+\s")
#: first words of the header and block lines, which carry no event
_KEYWORDS = frozenset(("date", "base", "internal", "no", "begin", "end"))


class LineASCReader(ASCReader):
    """``bad(line, text, reason)`` is told of each line that is not read;
    ``end`` is the timestamp of the last timestamped line."""

    def __init__(self, raw: Any, bad: Callable[[int, str, str], None]) -> None:
        super().__init__(raw)
        self._bad = bad
        self.end: float | None = None
        self.lines = 0

    def _header(self, text: str) -> bool:
        """Reads a header line (base, date); True if it was one."""
        lower = text.lower()
        if lower.startswith("base"):
            words = lower.split()
            if len(words) > 1 and words[1] in ("hex", "dec"):
                self.base = words[1]
                self._converted_base = self._check_base(self.base)
            return True
        return lower.split(None, 1)[0] in _KEYWORDS or lower.startswith("//")

    def __iter__(self) -> Iterator[Any]:
        for number, raw_line in numbered_lines(self.file):
            self.lines = number
            if raw_line is OVERLONG:
                self._bad(number, "", "an overlong line")
                continue
            text = raw_line.strip()
            if not text:
                continue
            if ASC_TRIGGER_REGEX.match(text):
                continue  # relative timestamps: the block's start time is not added
            if not _TIMESTAMPED.match(text):
                if not self._header(text):
                    self._bad(number, text, "not an ASC line")
                continue
            try:
                stamp, channel, rest = text.split(None, 2)
                timestamp = float(stamp)
                self.end = timestamp if self.end is None else max(self.end, timestamp)
                if not ASC_MESSAGE_REGEX.match(text):
                    continue  # another event (statistics, chip state, a comment): its time only
                kwargs: dict[str, Any] = {"timestamp": timestamp}
                if channel == "CANFD":
                    kwargs["is_fd"] = True
                    msg = self._process_fd_can_frame(rest, kwargs)
                else:
                    kwargs["channel"] = int(channel) - 1
                    msg = self._process_classic_can_frame(rest, kwargs)
            except (ValueError, IndexError, TypeError, OverflowError) as exc:
                self._bad(number, text, f"{type(exc).__name__}: {exc}")
                continue
            yield as_error_frame(from_message(msg, number))
