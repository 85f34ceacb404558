"""A bus's DBC files, read with cantools (the optional extra ``dbc``): the
messages with their ids, senders, cycle times and signals' layouts. The
only module of the model that imports cantools; the observers decode the
few signals they watch themselves (``observers/signals.py``), from the
layout read here."""

from __future__ import annotations

import re
from dataclasses import dataclass


@dataclass(frozen=True)
class DbcSignal:
    """Where a signal sits in its message and how its raw value becomes a
    physical one (raw * scale + offset); ``multiplexer_ids``: the values of
    the message's multiplexer for which it is present (None: always)."""

    name: str
    start: int
    length: int
    little_endian: bool
    signed: bool
    scale: float
    offset: float
    minimum: float | None
    maximum: float | None
    is_float: bool = False
    is_multiplexer: bool = False
    multiplexer_ids: tuple[int, ...] | None = None

    def layout(self) -> dict[str, object]:
        """What an observer needs to decode it (plain values: an
        observer's parameters are shown as JSON)."""
        return {"start": self.start, "length": self.length, "little_endian": self.little_endian,
                "signed": self.signed, "scale": self.scale, "offset": self.offset}


@dataclass(frozen=True)
class DbcMessage:
    name: str
    frame_id: int
    extended: bool
    length: int
    senders: tuple[str, ...]
    receivers: tuple[str, ...]
    cycle_ms: int | None
    signals: tuple[DbcSignal, ...]

    def signal(self, name: str) -> DbcSignal | None:
        return next((s for s in self.signals if s.name == name), None)

    @property
    def multiplexer(self) -> DbcSignal | None:
        return next((s for s in self.signals if s.is_multiplexer), None)


class DbcProblem(Exception):
    """A DBC file cantools cannot read (or cantools is not installed)."""


def read_dbc(path: str) -> list[DbcMessage]:
    """The file's messages in its order. Raises :class:`DbcProblem`."""
    try:
        import cantools  # here: the extra is needed only by a model that names a DBC
    except ImportError:
        raise DbcProblem("cantools is not installed (pip install 'candiag[dbc]')") from None
    try:
        db = cantools.database.load_file(path, database_format="dbc", strict=True)
    except OSError as exc:
        raise DbcProblem(exc.strerror or str(exc)) from None
    except UnicodeDecodeError as exc:
        raise DbcProblem(f"not text at byte {exc.start}") from None
    except (cantools.database.Error, ValueError, KeyError, TypeError, IndexError) as exc:
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        inner = re.fullmatch(r'DBC: "(.*)"', text)
        raise DbcProblem(inner.group(1) if inner else text) from None
    return [_message(m) for m in db.messages]


def _message(msg) -> DbcMessage:  # a cantools Message
    return DbcMessage(
        name=msg.name, frame_id=msg.frame_id, extended=bool(msg.is_extended_frame),
        length=msg.length, senders=tuple(msg.senders or ()),
        receivers=tuple(sorted(msg.receivers or ())),
        cycle_ms=msg.cycle_time if msg.cycle_time else None,
        signals=tuple(DbcSignal(
            name=s.name, start=s.start, length=s.length,
            little_endian=s.byte_order == "little_endian", signed=bool(s.is_signed),
            scale=float(s.scale), offset=float(s.offset),
            minimum=None if s.minimum is None else float(s.minimum),
            maximum=None if s.maximum is None else float(s.maximum),
            is_float=bool(s.is_float), is_multiplexer=bool(s.is_multiplexer),
            multiplexer_ids=tuple(s.multiplexer_ids) if s.multiplexer_ids else None)
            for s in msg.signals))
