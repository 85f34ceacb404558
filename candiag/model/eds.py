"""A CANopen node's EDS or DCF, read with canopen's importer: the
communication parameters of its PDOs (CiA 301), so that a model need not
repeat them. The only module of the model that imports canopen: the
loader reads the files the model names, as it reads the model itself."""

from __future__ import annotations

import configparser
from dataclasses import dataclass
from typing import Any, Mapping

from .types import PdoParameters, SdoWrite

#: CiA 301 communication parameter records: name -> index.
PDO_RECORDS = {**{f"rpdo{n}": 0x1400 + n - 1 for n in range(1, 5)},
               **{f"tpdo{n}": 0x1800 + n - 1 for n in range(1, 5)}}
COB_ID, TRANSMISSION_TYPE, INHIBIT_TIME, EVENT_TIMER = 1, 2, 3, 5
INVALID, EXTENDED = 1 << 31, 1 << 29
GUARD_TIME, LIFE_TIME_FACTOR = 0x100C, 0x100D


class DeviceFileProblem(Exception):
    """A file canopen cannot import: ``reason``, and the file's own line
    where the parser tells it."""

    def __init__(self, reason: str, line: int | None = None) -> None:
        super().__init__(reason)
        self.reason, self.line = reason, line


@dataclass(frozen=True)
class DeviceFile:
    """What candiag reads of an EDS or DCF: the PDOs by name (``tpdo1``),
    and the node guarding times (0x100C guard time in ms, 0x100D life time
    factor), None where the file has no such entry."""

    pdos: Mapping[str, PdoParameters]
    guard_ms: int | None = None
    life_factor: int | None = None
    #: a DCF's [DeviceComissioning] NodeID: the node it was made for
    commissioned_node_id: int | None = None


def read_device_file(path: str, node_id: int) -> DeviceFile:
    """The file's PDOs and guarding times, with ``$NODEID`` as ``node_id``;
    a DCF's ParameterValue before the DefaultValue. Raises
    :class:`DeviceFileProblem`."""
    import canopen  # here: a model without device files loads without it

    try:
        od = canopen.import_od(path, node_id)
    except OSError as exc:
        raise DeviceFileProblem(exc.strerror or str(exc)) from None
    except UnicodeDecodeError as exc:  # a ValueError, kept apart for its text
        raise DeviceFileProblem(f"not text at byte {exc.start}") from None
    except configparser.Error as exc:
        raise DeviceFileProblem(_first_line(exc), _line(exc)) from None
    except (ValueError, KeyError, TypeError, IndexError, canopen.ObjectDictionaryError) as exc:
        # canopen's own: a value that is no number, a missing section
        raise DeviceFileProblem(f"{type(exc).__name__}: {exc}") from None
    pdos = {}
    for name, index in PDO_RECORDS.items():
        if index in od:
            entries = {sub: _value(od[index], sub) for sub in (COB_ID, TRANSMISSION_TYPE,
                                                               INHIBIT_TIME, EVENT_TIMER)}
            if entries[COB_ID] is not None:
                pdos[name] = _parameters(entries)
    return DeviceFile(pdos, guard_ms=_value(od, GUARD_TIME), life_factor=_value(od, LIFE_TIME_FACTOR),
                      commissioned_node_id=_commissioned(path))


def with_writes(pdos: Mapping[str, PdoParameters],
                writes: tuple[SdoWrite, ...]) -> dict[str, PdoParameters]:
    """The PDOs as the node has them once the model's SDO writes to their
    communication parameters are applied (the model's word stands)."""
    out = dict(pdos)
    for name, index in PDO_RECORDS.items():
        mine = {w.subindex: w.value for w in writes
                if w.index == index and isinstance(w.value, int)}
        if not mine:
            continue
        old = out.get(name)
        entries: dict[int, Any] = {} if old is None else {
            COB_ID: (old.cob_id | (EXTENDED if old.extended else 0)
                     | (0 if old.valid else INVALID)),
            TRANSMISSION_TYPE: old.transmission_type,
            INHIBIT_TIME: None if old.inhibit_ms is None else round(old.inhibit_ms * 10),
            EVENT_TIMER: old.event_ms}
        entries.update(mine)
        if entries.get(COB_ID) is not None:
            out[name] = _parameters(entries)
    return out


def _parameters(entries: Mapping[int, Any]) -> PdoParameters:
    raw = int(entries[COB_ID])
    extended = bool(raw & EXTENDED)
    inhibit = entries.get(INHIBIT_TIME)
    return PdoParameters(
        cob_id=raw & (0x1FFFFFFF if extended else 0x7FF), extended=extended,
        valid=not raw & INVALID, transmission_type=entries.get(TRANSMISSION_TYPE),
        inhibit_ms=None if inhibit is None else inhibit / 10, event_ms=entries.get(EVENT_TIMER))


def _value(record: Any, sub: int) -> int | None:
    """An integer entry (a record's subindex, or an object of the
    dictionary), or None."""
    if sub not in record:
        return None
    var = record[sub]
    if not hasattr(var, "default"):  # a record or an array, not a value
        return None
    value = var.value if getattr(var, "value", None) is not None else var.default
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _commissioned(path: str) -> int | None:
    """A DCF's NodeID (canopen reads it only where no node id is given);
    None for an EDS or where the file has none."""
    if not path.lower().endswith(".dcf"):
        return None
    parser = configparser.RawConfigParser(strict=False)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    try:
        parser.read(path, encoding="utf-8")  # canopen imported it: it reads
        return int(parser.get("DeviceComissioning", "NodeID", fallback=""), 0)
    except (configparser.Error, ValueError, OSError):
        return None


def _line(exc: configparser.Error) -> int | None:
    line = getattr(exc, "lineno", None)
    if line is None and getattr(exc, "errors", None):
        line = exc.errors[0][0]
    return line


def _first_line(exc: configparser.Error) -> str:
    """configparser's message without its file name and line (said apart)."""
    if isinstance(exc, configparser.MissingSectionHeaderError):
        return f"a '[section]' before the first key, got {exc.line.strip()!r}"
    if isinstance(exc, configparser.ParsingError) and getattr(exc, "errors", None):
        return f"a line that is no 'key = value' nor '[section]': {exc.errors[0][1]}"
    if isinstance(exc, configparser.DuplicateSectionError):
        return f"section {exc.section!r} twice"
    if isinstance(exc, configparser.DuplicateOptionError):
        return f"key {exc.option!r} twice in section {exc.section!r}"
    return str(exc).splitlines()[0]
