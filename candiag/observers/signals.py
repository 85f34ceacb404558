"""Observers of a DBC message's decoded signal: a value inside a range, a
value that must change within a time (a stuck sensor), a message counter
that steps by one. Each decodes only its own signal, from the layout the
loader read out of the DBC (``model/dbc.py``), and only from the frames the
router gives it: a frame nobody watches is never decoded."""

from __future__ import annotations

from typing import Any, Mapping

from ..model.types import Observer, ObserverState
from .base import INF, OK, UNKNOWN, VIOLATED, ObserverLogic, ms


def decode_raw(data: bytes, layout: Mapping[str, Any]) -> int | None:
    """A signal's raw value (DBC bit numbering: ``start`` is the least
    significant bit of a little-endian signal, the most significant of a
    big-endian one), or None if the frame is too short to hold it."""
    start, length = layout["start"], layout["length"]
    if layout["little_endian"]:
        end = start + length
        need = (end + 7) // 8
        if len(data) < need:
            return None
        raw = (int.from_bytes(data[:need], "little") >> start) & ((1 << length) - 1)
    else:
        first = (start // 8) * 8 + 7 - start % 8  # counted from the first byte's top bit
        end = first + length
        need = (end + 7) // 8
        if len(data) < need:
            return None
        raw = (int.from_bytes(data[:need], "big") >> (8 * need - end)) & ((1 << length) - 1)
    if layout["signed"] and raw >> (length - 1):
        raw -= 1 << length
    return raw


def physical(raw: int, layout: Mapping[str, Any]) -> float:
    return raw * layout["scale"] + layout["offset"]


class SignalObserver(ObserverLogic):
    """Decoding shared by the three: the signal's raw value of a frame, or
    None where the frame is too short (counted as malformed) or its
    multiplexer says the signal is not in it."""

    def __init__(self, spec: Observer) -> None:
        super().__init__(spec)
        self.layout = spec.params["layout"]
        self.mux = spec.params.get("multiplexer")
        self.mux_ids = frozenset(self.mux["ids"]) if self.mux else frozenset()
        self.signal = spec.params["signal"]
        self.malformed = 0

    def _raw(self, data: bytes) -> int | None:
        if self.mux is not None:
            selector = decode_raw(data, self.mux)
            if selector is None:
                self.malformed += 1
                return None
            if selector not in self.mux_ids:
                return None
        raw = decode_raw(data, self.layout)
        if raw is None:
            self.malformed += 1
        return raw


class SignalRange(SignalObserver):
    """Every decoded value in [min, max] since the last reset: one outside
    holds the observer violated until the repair resets it (as an EMCY
    does); ok from the first value inside."""

    def __init__(self, spec: Observer) -> None:
        super().__init__(spec)
        self.lo, self.hi = float(spec.params["min"]), float(spec.params["max"])
        self._reset(0.0)

    def _reset(self, now: float) -> None:
        self.values = 0
        self.last: float | None = None
        self.outside: tuple[float, float] | None = None  # (value, when): the first one outside

    def feed(self, now: float, data: bytes) -> None:
        raw = self._raw(data)
        if raw is None:
            return
        value = physical(raw, self.layout)
        self.values += 1
        self.last = value
        if self.outside is None and not self.lo <= value <= self.hi:
            self.outside = (value, now)
            self.due = 0.0
        elif self.state is UNKNOWN:
            self.due = 0.0

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        self.due = INF  # only a value changes it
        if self.outside is not None:
            value, at = self.outside
            return VIOLATED, f"{self.signal} = {value:g}, outside [{self.lo:g}, {self.hi:g}]", at
        if self.last is None:
            return UNKNOWN, f"no {self.signal} decoded yet", now
        return OK, f"{self.signal} = {self.last:g}", now


class SignalChange(SignalObserver):
    """The value must change within ``within_ms`` (a stuck sensor sends the
    same value for ever). Unknown until a value is decoded; then violated
    once a value has stood for longer than the window, ok again at the next
    change."""

    def __init__(self, spec: Observer) -> None:
        super().__init__(spec)
        self.within = float(spec.params["within_ms"]) / 1e3
        self._reset(0.0)

    def _reset(self, now: float) -> None:
        self.value: int | None = None
        self.changed = now  # when the value last changed (or was first seen)
        self.changes = 0

    def feed(self, now: float, data: bytes) -> None:
        raw = self._raw(data)
        if raw is None or raw == self.value:
            return
        if self.value is not None:
            self.changes += 1
        self.value, self.changed = raw, now
        if self.state is not OK:
            self.due = 0.0
        # in OK a change only moves the deadline later: a due from before covers it

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        if self.value is None:
            self.due = INF
            return UNKNOWN, f"no {self.signal} decoded yet", now
        value = physical(self.value, self.layout)
        deadline = self.changed + self.within
        if now > deadline:
            self.due = INF  # only a change ends it
            return VIOLATED, f"{self.signal} stuck at {value:g} for {ms(now - self.changed)} " \
                             f"(must change within {ms(self.within)})", deadline
        self.due = deadline
        return OK, f"{self.signal} = {value:g}, changed {ms(now - self.changed)} ago", self.changed


class MessageCounter(SignalObserver):
    """Each frame's counter is the one after the previous frame's: raw
    values modulo ``modulo``, or the next of ``sequence`` (a multiplexer
    stepping through the values its signals are sent for). A skip (a lost
    frame) or a repeat holds the observer violated until the repair resets
    it; ok from the second frame in step."""

    def __init__(self, spec: Observer) -> None:
        super().__init__(spec)
        self.modulo = spec.params.get("modulo")
        sequence = spec.params.get("sequence") or ()
        self.following = {v: sequence[(i + 1) % len(sequence)] for i, v in enumerate(sequence)}
        self._reset(0.0)

    def _reset(self, now: float) -> None:
        self.previous: int | None = None
        self.steps = 0
        self.broken: tuple[int, int, float] | None = None  # (expected, got, when): the first

    def _next(self, value: int) -> int | None:
        if self.modulo is not None:
            return (value + 1) % self.modulo
        return self.following.get(value)

    def feed(self, now: float, data: bytes) -> None:
        raw = self._raw(data)
        if raw is None:
            return
        previous, self.previous = self.previous, raw
        if previous is None:
            return
        expected = self._next(previous)
        if raw == expected:
            self.steps += 1
            if self.state is UNKNOWN:
                self.due = 0.0
        elif self.broken is None:
            self.broken = (-1 if expected is None else expected, raw, now)
            self.due = 0.0

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        self.due = INF  # only a frame changes it
        if self.broken is not None:
            expected, got, at = self.broken
            return VIOLATED, f"{self.signal} went to {got}, expected {expected}", at
        if not self.steps:
            return UNKNOWN, f"{self.signal}: waiting for two frames", now
        return OK, f"{self.signal} = {self.previous}, {self.steps} steps", now
