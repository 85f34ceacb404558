"""Lines of a text log, bounded: a log is read in chunks of :data:`CHUNK`
bytes and no line may hold more than :data:`MAX_LINE` characters, so a
file with no newline at all (``/dev/zero`` copied to disk, a gzip of
zeros) costs a chunk of memory, not its size."""

from __future__ import annotations

from typing import BinaryIO, Iterator

CHUNK = 1 << 16
#: the longest line read (a candump CAN FD line is under 200 characters,
#: an .asc CAN FD line under 400)
MAX_LINE = 4096

#: what an overlong line is yielded as
OVERLONG = None


def numbered_lines(raw: BinaryIO) -> Iterator[tuple[int, str | None]]:
    """(line number from 1, text without the newline) for each line of a
    binary stream decoded as latin-1 (every byte is a character: nothing
    fails to decode; a log is ASCII); :data:`OVERLONG` as the text of a
    line longer than :data:`MAX_LINE`."""
    n = 0
    partial = ""
    overlong = False  # inside a line already too long: its rest is dropped
    while True:
        chunk = raw.read(CHUNK)
        if not chunk:
            break
        pieces = chunk.decode("latin-1").split("\n")
        # pieces[0] goes on with the current line, pieces[-1] starts the next
        if overlong:
            if len(pieces) == 1:
                continue
            n += 1
            yield n, OVERLONG
            overlong = False
            partial = pieces.pop()
            whole = pieces[1:]
        else:
            pieces[0] = partial + pieces[0]
            partial = pieces.pop()
            whole = pieces
        for text in whole:
            n += 1
            yield n, text if len(text) <= MAX_LINE else OVERLONG
        if len(partial) > MAX_LINE:
            overlong, partial = True, ""
    if overlong:
        yield n + 1, OVERLONG
    elif partial:
        yield n + 1, partial


class TextLines:
    """The bounded lines as a text file for python-can's text readers (an
    iterator of lines with their newline); an overlong line raises
    ValueError. ``line`` is the number of the last line handed out."""

    def __init__(self, raw: BinaryIO) -> None:
        self._raw = raw
        self._lines = numbered_lines(raw)
        self.line = 0
        self.text = ""  # the last line handed out
        self._header = False

    def __iter__(self) -> "TextLines":
        return self

    def __next__(self) -> str:
        if self._header:
            self._header = False
            return "\n"
        self.line, text = next(self._lines)
        if text is OVERLONG:
            self.text = ""
            raise ValueError(f"longer than {MAX_LINE} characters")
        self.text = text
        return text + "\n"

    def resume(self) -> None:
        """A reader that skips a header line goes on at the next line: it
        gets an empty one first."""
        self._header = True

    def readline(self) -> str:
        try:
            return next(self)
        except StopIteration:
            return ""

    def close(self) -> None:
        self._raw.close()
