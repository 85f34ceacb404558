"""Recorded bus logs (the edge of ``candiag replay``): any format
python-can reads, opened safely and read to the end whatever is in them.

- Only a regular file is opened (``-`` is standard input): a FIFO, a
  device (``/dev/zero``) or a directory is refused at once.
- Text formats are read in bounded lines (:mod:`.lines`), binary objects
  with bounded sizes (:mod:`.blf`): memory stays flat in the log's length.
- candump ``.log`` and ``.asc`` are read line by line by readers of our
  own (:mod:`.candump`, :mod:`.asc`), a
  ``.csv`` by python-can's reader, a new one after a line it fails on: a
  line that cannot be read is counted and skipped, the first
  :data:`MAX_REPORTED` kept with their numbers, the rest is read on. A BLF
  is read by a reader of our own (:mod:`.blf`): a container or an object
  in one that cannot be read is counted and skipped the same way (its
  number the file's object, the container). Other formats (TRC, ...), and
  a BLF whose own framing breaks, stop at their first broken record
  (:attr:`BusLog.error`).
- An id with SocketCAN's CAN_ERR_FLAG is an error frame in every format,
  its class bits and data kept.
- Where the format records the recording's end (BLF's header, the last
  timestamped line of an ``.asc``), :attr:`BusLog.end` has it.
"""

from __future__ import annotations

import gzip
import os
import stat
import sys
from dataclasses import dataclass
from typing import Any, BinaryIO, Iterator

from ..errors import AdapterError
from .frame import CAN_ERR_FLAG, Frame, as_error_frame
from .lines import OVERLONG, MAX_LINE, TextLines, numbered_lines

__all__ = ["BusLog", "BadLine", "Frame", "LogError", "FORMATS", "CAN_ERR_FLAG", "MAX_LINE"]

#: bad lines kept with their text (all are counted)
MAX_REPORTED = 5
#: file name suffix -> format
FORMATS = {".log": "log", ".asc": "asc", ".blf": "blf", ".csv": "csv", ".trc": "trc",
           ".db": "db", ".mf4": "mf4"}


class LogError(AdapterError):
    """A recorded log that cannot be opened (or, for :func:`read_log`'s
    callers, read on)."""


@dataclass(frozen=True)
class BadLine:
    line: int
    text: str
    reason: str

    def to_json(self) -> dict:
        return {"line": self.line, "text": self.text, "reason": self.reason}


def _format_of(path: str, fmt: str | None) -> tuple[str, bool]:
    """(format, gzip'd) from ``fmt`` (``log``, ``blf.gz``, ...) or the name."""
    name = (f".{fmt}" if fmt else os.path.basename(path)).lower()
    compressed = name.endswith(".gz")
    if compressed:
        name = name[:-3]
    suffix = os.path.splitext(name)[1] if not fmt else name[name.find("."):]
    if suffix not in FORMATS:
        known = ", ".join(sorted(f[1:] for f in FORMATS))
        what = f"format {fmt!r}" if fmt else f"{path}: a log named {suffix or 'without a suffix'}"
        raise LogError(f"{what}: expected one of {known} (optionally .gz); name it or pass --format")
    return FORMATS[suffix], compressed


def _open_regular(path: str) -> BinaryIO:
    """``path`` opened for reading if it is a regular file (opened without
    blocking and then looked at: a FIFO swapped in meanwhile blocks nothing)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror}") from exc
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise LogError(f"{path}: not a regular file (a FIFO, a device or a directory is not read; "
                       "'-' reads standard input)")
    return os.fdopen(fd, "rb")


class BusLog:
    """One recorded log: iterate it once for its frames (``can.Message`` or
    :class:`Frame`, in file order). Afterwards: ``lines`` (or records)
    read, ``skipped`` and ``bad`` (the first few unreadable lines), ``end``
    (the recording's end on the frames' clock, where the format has it,
    and ``end_from``), ``error`` (why reading stopped early, or None)."""

    def __init__(self, path: str, fmt: str | None = None) -> None:
        self.path = path
        raw: BinaryIO = sys.stdin.buffer if path == "-" else _open_regular(path)
        try:
            self.format, compressed = _format_of(path, fmt or ("log" if path == "-" else None))
        except LogError:
            if path != "-":
                raw.close()
            raise
        self.lines = 0
        self.skipped = 0
        self.bad: list[BadLine] = []
        self.end: float | None = None
        self.end_from: str | None = None
        self.error: str | None = None
        self._raw = gzip.GzipFile(fileobj=raw, mode="rb") if compressed else raw  # type: ignore[assignment]

    # -- what was read -----------------------------------------------------
    def bad_line(self, line: int, text: str, reason: str) -> None:
        self.skipped += 1
        if len(self.bad) < MAX_REPORTED:
            self.bad.append(BadLine(line, text[:120], reason))

    @property
    def unit(self) -> str:
        """What ``lines`` and a bad line's number count: lines, or a BLF's
        own objects (its containers)."""
        return "object" if self.format == "blf" else "line"

    @property
    def unreadable(self) -> bool:
        """Some part of the log could not be read."""
        return bool(self.skipped or self.error)

    # -- reading ---------------------------------------------------------------
    def __iter__(self) -> Iterator[Any]:
        self._position = lambda: self.lines
        try:
            if self.format == "log":
                yield from self._candump()
            else:
                yield from self._python_can()
        except Exception as exc:  # noqa: BLE001 - a reader fails in many ways on corrupt input
            unit = "line" if self.format in ("log", "asc", "csv", "trc") else "record"
            self.error = f"{self.path}: broken at {unit} {self._position()}: {type(exc).__name__}: {exc}"
        finally:
            try:
                self._raw.close()
            except Exception:  # noqa: BLE001 - a broken gzip may fail to close too
                pass

    def _candump(self) -> Iterator[Frame]:
        from .candump import parse_line

        bad = self.bad_line
        for number, text in numbered_lines(self._raw):
            self.lines = number
            if text is OVERLONG:
                bad(number, "", f"longer than {MAX_LINE} characters")
                continue
            try:
                frame = parse_line(text, number)
            except (ValueError, OverflowError) as exc:
                bad(number, text, str(exc))
                continue
            if frame is not None:
                yield frame

    def _csv(self, lines: TextLines) -> Iterator[Any]:
        """python-can's CSV reader, a new one after each line it fails on
        (its lines are independent; the header it skips is an empty line)."""
        import can

        while True:
            try:
                for msg in can.CSVReader(lines):
                    yield as_error_frame(msg)
                return
            except (ValueError, TypeError) as exc:  # binascii.Error is a ValueError
                self.bad_line(lines.line, lines.text, f"{type(exc).__name__}: {exc}")
                lines.resume()

    def _python_can(self) -> Iterator[Any]:
        import can

        reader: Any
        count = 0
        if self.format == "asc":
            from .asc import ASCReader

            reader = ASCReader(self._raw, self.bad_line)
            self._position = lambda: reader.lines
        elif self.format == "blf":
            from .blf import BLFReader

            self._position = lambda: 0  # the file header
            reader = BLFReader(self._raw, self.bad_line)
            self._position = lambda: reader.objects
        elif self.format in ("csv", "trc"):
            lines = TextLines(self._raw)
            self._position = lambda: lines.line
            reader = can.TRCReader(lines) if self.format == "trc" else None
        else:  # db, mf4: python-can opens them itself (by path; not from standard input)
            if self.path == "-":
                raise LogError(f"a .{self.format} log cannot be read from standard input")
            self._raw.close()
            self._position = lambda: count
            reader = can.LogReader(self.path)
        if self.format in ("asc", "blf"):
            yield from reader  # they mark error frames themselves
        elif self.format == "csv":
            yield from self._csv(lines)
        else:
            for msg in reader:
                count += 1
                yield as_error_frame(msg)
        self.lines = self._position()
        end = getattr(reader, "end", None)
        if end is not None:
            self.end = end
            self.end_from = "the BLF header" if self.format == "blf" else "the last line of the .asc"
