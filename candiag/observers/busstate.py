"""The bus-state observer and the decoding of SocketCAN error frames
(``linux/can/error.h``).

An error frame's CAN id holds the error classes; data bytes give details
(data[1]: controller state, data[2..3]: protocol violation). Error-warning
is only reported; error-passive and bus-off are violations, as is an error
frame rate above the bound, a bus that is entirely silent when frames are
expected, or a bus load above its bound (``max_load_percent`` of the
bitrate over ``load_window_ms``; by default 90 % over 1 s).

The controller's state is named as the error frames tell it, in the words
of the field (error-active, error-warning, error-passive, bus-off, and
restarted after a bus-off), with the transmit and receive error counters
(TEC, REC: data[6] and data[7] with ``CAN_ERR_CNT``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

from ..model.types import Observer, ObserverState
from .base import INF, OK, UNKNOWN, VIOLATED, Notice, ObserverLogic, ms

# error classes (CAN id of an error frame)
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200

ERROR_CLASSES = {
    CAN_ERR_TX_TIMEOUT: "tx_timeout", CAN_ERR_LOSTARB: "lost_arbitration",
    CAN_ERR_CRTL: "controller", CAN_ERR_PROT: "protocol", CAN_ERR_TRX: "transceiver",
    CAN_ERR_ACK: "no_ack", CAN_ERR_BUSOFF: "bus_off", CAN_ERR_BUSERROR: "bus_error",
    CAN_ERR_RESTARTED: "restarted", CAN_ERR_CNT: "counters",
}

#: the controller's states (CAN 2.0: the error counters' thresholds)
ERROR_ACTIVE, ERROR_WARNING, ERROR_PASSIVE, BUS_OFF = (
    "error-active", "error-warning", "error-passive", "bus-off")
RESTARTED = "restarted"
#: the controller states passed through that are kept (the last ones)
MAX_TRANSITIONS = 32

# controller status, data[1] with CAN_ERR_CRTL
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40


@dataclass(frozen=True)
class ErrorFrame:
    classes: tuple[str, ...]
    warning: bool
    passive: bool
    active: bool
    bus_off: bool
    restarted: bool
    tx_errors: int | None
    rx_errors: int | None


def decode_error_frame(can_id: int, data: bytes) -> ErrorFrame:
    can_id &= 0x1FFFFFFF
    classes = tuple(name for bit, name in ERROR_CLASSES.items() if can_id & bit)
    ctrl = data[1] if len(data) > 1 and can_id & CAN_ERR_CRTL else 0
    counters = can_id & CAN_ERR_CNT and len(data) > 7
    return ErrorFrame(
        classes=classes,
        warning=bool(ctrl & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING)),
        passive=bool(ctrl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE)),
        active=bool(ctrl & CAN_ERR_CRTL_ACTIVE),
        bus_off=bool(can_id & CAN_ERR_BUSOFF),
        restarted=bool(can_id & CAN_ERR_RESTARTED),
        tx_errors=data[6] if counters else None,
        rx_errors=data[7] if counters else None,
    )


#: what BusState.controller_state() returns
CONTROLLER_STATES = ("error_active", "error_warning", "error_passive", "bus_off", "down")
#: the controller's states (as text and JSON name them) as the metrics' labels
_METRIC_STATE = {ERROR_ACTIVE: "error_active", ERROR_WARNING: "error_warning",
                 ERROR_PASSIVE: "error_passive", BUS_OFF: "bus_off"}


def controller_state(err: ErrorFrame) -> str | None:
    """The controller state an error frame tells (None: it tells none):
    its flags first, else its counters (96: warning, 128: passive)."""
    if err.bus_off:
        return BUS_OFF
    if err.restarted:
        return RESTARTED
    if err.passive:
        return ERROR_PASSIVE
    if err.warning:
        return ERROR_WARNING
    if err.active:
        return ERROR_ACTIVE
    if err.tx_errors is not None and err.rx_errors is not None:
        worst = max(err.tx_errors, err.rx_errors)
        return ERROR_PASSIVE if worst >= 128 else ERROR_WARNING if worst >= 96 else ERROR_ACTIVE
    return None


#: error frames kept for the rate at most (a flood at one instant, as a log
#: whose times are unreadable gives, must not grow memory; the rate it
#: shows is then far over any bound anyway)
MAX_ERRORS = 65536


class BusState(ObserverLogic):
    """Bus-off, error-passive, error frames per second, silence. Each state
    the controller passes through is a notice (``controller bus-off``)."""

    makes_notices = True

    WINDOW_S = 1.0
    #: how often the bus load is looked at
    LOAD_STEP_S = 0.1

    def __init__(self, spec: Observer) -> None:
        super().__init__(spec)
        p = spec.params
        self.max_rate = float(p.get("max_error_rate") if p.get("max_error_rate") is not None else 10.0)
        self.silent = float(p["silent_ms"]) / 1e3 if p.get("silent_ms") else None
        self.max_load = float(p["max_load_percent"]) if p.get("max_load_percent") is not None \
            else 90.0
        self.load_window = float(p["load_window_ms"]) / 1e3 if p.get("load_window_ms") else 1.0
        #: bit/s of the bus (the frame router sets it from the model); None:
        #: the load is not judged
        self.bitrate: float | None = None
        #: the bus's frame counts (the frame router's FrameStats: its ``bits``
        #: on the wire so far give the load); None until a router sets it
        self.stats: Any = None
        self._reset(0.0)

    @property
    def bits(self) -> float:
        return self.stats.bits if self.stats is not None else 0.0

    def _reset(self, now: float) -> None:
        self.load_marks: deque[tuple[float, float]] = deque([(now, self.bits)])
        self.over_since: float | None = None
        self.last_frame: float | None = None
        self.errors: deque[float] = deque(maxlen=MAX_ERRORS)
        self.by_class: dict[str, int] = {}
        self.error_frames = 0
        self.bus_off_at: float | None = None
        self.passive_at: float | None = None
        #: the controller's state as the error frames told it, the states
        #: it passed through (oldest first), and its error counters
        self.controller = ERROR_ACTIVE
        self.transitions: deque[tuple[float, str]] = deque(maxlen=MAX_TRANSITIONS)
        self.tec: int | None = None
        self.rec: int | None = None
        self.down_since: float | None = None  # the interface is down (ENETDOWN)

    def frame(self, now: float) -> None:
        self.due = 0.0
        self.last_frame = now
        if self.bus_off_at is not None and now > self.bus_off_at:
            self.bus_off_at = None  # frames flow again: the controller recovered
            self._enter(now, ERROR_ACTIVE)

    def _enter(self, now: float, state: str) -> None:
        if state != self.controller or state == RESTARTED:
            self.transitions.append((now, state))
            counters = f" (TEC {self.tec} REC {self.rec})" if self.tec is not None else ""
            self.notices.append(Notice(self.id, now, f"controller {state}{counters}"))
        self.controller = state

    def error_frame(self, now: float, err: ErrorFrame) -> None:
        self.error_frames += 1
        self.due = 0.0
        for name in err.classes:
            self.by_class[name] = self.by_class.get(name, 0) + 1
        self.errors.append(now)
        if err.tx_errors is not None:
            self.tec, self.rec = err.tx_errors, err.rx_errors
        state = controller_state(err)
        if state == BUS_OFF:
            self.bus_off_at = now
        elif state == RESTARTED:  # a restarted controller is error-active, its counters 0
            self.bus_off_at = self.passive_at = None
            self._enter(now, RESTARTED)
            state = ERROR_ACTIVE
            if err.tx_errors is None:
                self.tec = self.rec = 0
        elif state == ERROR_PASSIVE:
            self.passive_at = now
        elif state is not None:
            self.passive_at = None
        if state is not None:
            self._enter(now, state)

    def interface_down(self, now: float, down: bool) -> None:
        """The frame source reports the interface down (ENETDOWN) or up."""
        self.down_since = now if down else None
        self.due = 0.0

    def controller_state(self) -> str:
        """The CAN controller's state as the error frames and the source tell
        it: one of CONTROLLER_STATES."""
        if self.down_since is not None:
            return "down"
        return _METRIC_STATE.get(self.controller, "error_active")  # restarted: active again

    def rate(self, now: float) -> float:
        errors = self.errors
        while errors and errors[0] < now - self.WINDOW_S:
            errors.popleft()
        return len(errors) / self.WINDOW_S

    def load(self, now: float) -> float | None:
        """Percent of the bitrate used over the last ``load_window`` (None
        before a whole window was seen since the reset)."""
        marks = self.load_marks
        if not marks or now > marks[-1][0]:
            marks.append((now, self.bits))
        while len(marks) > 1 and marks[1][0] <= now - self.load_window:
            marks.popleft()
        t0, bits0 = marks[0]
        if not self.bitrate or now - t0 < self.load_window:
            return None
        return 100.0 * (self.bits - bits0) / (self.bitrate * (now - t0))

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        # The frame router sets last_frame itself, without a call: wherever
        # a frame could change the state, every tick looks (due 0).
        if self.down_since is not None:
            self.due = INF  # until the source says it is up
            return VIOLATED, "interface down", self.down_since
        if self.bus_off_at is not None:
            self.due = INF  # until a frame (frame()) or a restart error frame
            return VIOLATED, "bus-off", self.bus_off_at
        rate = self.rate(now)
        if rate > self.max_rate:
            return VIOLATED, f"{rate:.0f} error frames/s (max {self.max_rate:g})", self.errors[-1]
        if self.passive_at is not None:
            if now - self.passive_at <= self.WINDOW_S or rate > 0:
                return VIOLATED, "error-passive", self.passive_at
            self.passive_at = None  # a second without errors: back to active
        if self.silent is not None:
            last = self.last_frame
            if last is None:
                if now - self.started >= self.silent:
                    return VIOLATED, f"bus silent for {ms(now - self.started)}", self.started + self.silent
                return UNKNOWN, "waiting for frames", now
            if now - last > self.silent:
                return VIOLATED, f"bus silent for {ms(now - last)}", last + self.silent
        elif self.last_frame is None and not self.error_frames:
            return UNKNOWN, "waiting for frames", now
        load = self.load(now) if self.bitrate else None
        if load is not None and load > self.max_load:
            if self.over_since is None:
                self.over_since = now
            self.due = now + self.LOAD_STEP_S
            return VIOLATED, (f"bus load {load:.0f} % over {ms(self.load_window)}"
                              f" (max {self.max_load:g} %)"), self.over_since
        self.over_since = None
        if not self.errors and self.passive_at is None:  # errors age out: look every tick
            self.due = INF if self.silent is None else self.last_frame + self.silent  # type: ignore[operator]
        if self.bitrate:
            self.due = min(self.due, now + self.LOAD_STEP_S)
        counters = f", TEC {self.tec} REC {self.rec}" if self.tec is not None else ""
        return OK, f"{self.controller}, {rate:.0f} error frames/s{counters}", now

    def controller_status(self) -> dict:
        """The controller's state, counters and the states it passed
        through, for the report."""
        return {"controller": self.controller, "tec": self.tec, "rec": self.rec,
                "controller_states": [state for _, state in self.transitions]}
