"""CANopen observers: the heartbeat consumer (CiA 301) and EMCY."""

from __future__ import annotations

from dataclasses import dataclass

from ..model.types import NMTState, Observer, ObserverState
from .base import INF, OK, UNKNOWN, VIOLATED, Notice, ObserverLogic, ms


def nmt_state(data: bytes) -> NMTState | None:
    """The NMT state of a heartbeat or a node guard reply (byte 0 without
    the toggle bit), or None if the frame holds none."""
    if len(data) < 1:
        return None
    try:
        return NMTState.from_code(data[0] & 0x7F)
    except ValueError:
        return None


class Heartbeat(ObserverLogic):
    """Heartbeat consumer. Monitoring starts at the first heartbeat, or at
    start-up for a mandatory node; a heartbeat older than the consumer time
    is a loss; the NMT state must be in the expected set. A boot-up in the
    middle of operation is a reset nobody asked for (a brown-out), unless
    the agent announced it (:meth:`expect_bootup`): a notice, and a
    violation until the observer is reset, even when the node comes straight
    back to operational, since a reset node has lost the configuration the
    agent gave it (its SDO list): the repair re-applies it."""

    makes_notices = True

    def __init__(self, spec: Observer) -> None:
        super().__init__(spec)
        p = spec.params
        self.consumer = float(p["consumer_ms"]) / 1e3
        self.expected = frozenset(NMTState(s) for s in p["states"])
        self.mandatory = bool(p.get("mandatory"))
        #: the agent's own reset of the node: a boot-up until then is its own.
        #: The observer's reset at the repair's end keeps it for what arrived
        #: before then: the frames of the repair (a heartbeat from before the
        #: NMT reset, then the boot-up) may be routed only after it, read in
        #: a later batch; a boot-up that arrives after it is no longer its own
        self._expect_bootup_until = -1.0
        self._reset(0.0)

    def _reset(self, now: float) -> None:
        self.last: float | None = None
        self.nmt: NMTState | None = None
        self.bootups = 0
        self.unexpected_bootups = 0
        self.reset_at: float | None = None  # the last unexpected boot-up
        self.malformed = 0
        self._expect_bootup_until = min(self._expect_bootup_until, now)

    def expect_bootup(self, until: float) -> None:
        """The agent resets the node: a boot-up before ``until`` is expected."""
        self._expect_bootup_until = until

    def feed(self, now: float, data: bytes) -> None:
        state = nmt_state(data)
        if state is None:
            self.malformed += 1
            return
        if state is NMTState.BOOTUP:
            self.bootups += 1
            if self.last is not None and now <= self._expect_bootup_until:
                self.reset_at = None  # the agent's reset: it configures the node again
            elif self.last is not None:
                self.unexpected_bootups += 1
                self.reset_at = now
                self.notices.append(Notice(self.id, now, "unexpected boot-up: the node reset "
                                                         "without being asked"))
        self.last = now
        self.nmt = state
        if self.state is not OK or state not in self.expected:
            self.due = 0.0
        elif self.reset_at is None:  # in time, in state, and ok: nothing changes until it is late
            self.due = now + self.consumer

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        last = self.last
        self.due = INF  # violations end only with a heartbeat
        if last is None:
            deadline = self.started + self.consumer
            if self.mandatory and now >= deadline:
                return VIOLATED, f"no heartbeat within {ms(self.consumer)}", deadline
            if self.mandatory:
                self.due = deadline
            return UNKNOWN, "waiting for the first heartbeat", now
        if self.reset_at is not None:
            return VIOLATED, ("unexpected boot-up: the node reset without being asked "
                              "(its configuration is lost)"), self.reset_at
        if now - last > self.consumer:
            return VIOLATED, f"heartbeat lost: none for {ms(now - last)} (consumer time " \
                             f"{ms(self.consumer)})", last + self.consumer
        assert self.nmt is not None
        if self.nmt not in self.expected:
            wanted = ", ".join(sorted(s.value for s in self.expected))
            return VIOLATED, f"NMT state {self.nmt.value}, expected {wanted}", last
        self.due = last + self.consumer
        return OK, f"{self.nmt.value}, last {ms(now - last)} ago", last


#: CiA 301 emergency error code classes (high byte, or the whole code)
EMCY_CLASSES = {
    0x00: "error reset or no error", 0x10: "generic error", 0x20: "current",
    0x21: "current, device input side", 0x22: "current inside the device",
    0x23: "current, device output side", 0x30: "voltage", 0x31: "mains voltage",
    0x32: "voltage inside the device", 0x33: "output voltage", 0x40: "temperature",
    0x41: "ambient temperature", 0x42: "device temperature", 0x50: "device hardware",
    0x60: "device software", 0x61: "internal software", 0x62: "user software",
    0x63: "data set", 0x70: "additional modules", 0x80: "monitoring",
    0x81: "communication", 0x82: "protocol error", 0x90: "external error",
    0xF0: "additional functions", 0xFF: "device specific",
}
EMCY_CODES = {
    0x8110: "CAN overrun (objects lost)", 0x8120: "CAN in error passive mode",
    0x8130: "life guard or heartbeat error", 0x8140: "recovered from bus off",
    0x8150: "CAN-ID collision", 0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded", 0x8240: "unexpected SYNC data length",
    0x8250: "RPDO timeout",
}


@dataclass(frozen=True)
class Emergency:
    code: int
    register: int
    manufacturer: bytes

    @property
    def text(self) -> str:
        name = EMCY_CODES.get(self.code) or EMCY_CLASSES.get(self.code >> 8) \
            or EMCY_CLASSES.get((self.code >> 8) & 0xF0, "unknown")
        return f"EMCY 0x{self.code:04X} ({name}), error register 0x{self.register:02X}" + (
            f", manufacturer {self.manufacturer.hex()}" if any(self.manufacturer) else "")


def decode_emcy(data: bytes) -> Emergency | None:
    """The CiA 301 layout: code (2 bytes, little endian), error register,
    5 manufacturer bytes. None if the frame is too short to be one."""
    if len(data) < 3:
        return None
    return Emergency(int.from_bytes(data[0:2], "little"), data[2], bytes(data[3:8]))


class Emcy(ObserverLogic):
    """No emergency since the last reset: the node is in error from an EMCY
    until its error-reset EMCY (code 0x0000)."""

    makes_notices = True

    def __init__(self, spec: Observer) -> None:
        super().__init__(spec)
        self._reset(0.0)

    def _reset(self, now: float) -> None:
        self.active: Emergency | None = None
        self.active_since = now
        self.count = 0
        self.malformed = 0
        self.history: list[tuple[float, Emergency]] = []

    def feed(self, now: float, data: bytes) -> None:
        emcy = decode_emcy(data)
        if emcy is None or len(data) < 8:
            self.malformed += 1
            if emcy is None:
                return
        self.count += 1
        self.due = 0.0
        self.history = (self.history + [(now, emcy)])[-20:]
        if emcy.code == 0:
            self.active = None
        else:
            self.active, self.active_since = emcy, now
            self.notices.append(Notice(self.id, now, emcy.text))

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        self.due = INF  # only an EMCY changes it
        if self.active is not None:
            return VIOLATED, self.active.text, self.active_since
        return OK, "no emergency", now


class NodeGuard(ObserverLogic):
    """Node guarding (CiA 301), watched from the side: the master's guard
    requests (remote frames on 0x700+id) and the node's replies (one byte:
    the toggle bit 7, which alternates from reply to reply, and the NMT
    state). Violated while a request has gone unanswered for ``answer_ms``,
    while the master has sent no request for the node life time (guard
    time x life time factor: the node itself then sees a life guarding
    error), or while the last reply repeated the toggle bit (a reply was
    lost, or the node reset) or gave an NMT state outside ``states``. A
    boot-up message is no reply: the toggle starts afresh after it."""

    makes_notices = True

    def __init__(self, spec: Observer) -> None:
        super().__init__(spec)
        p = spec.params
        self.answer = float(p["answer_ms"]) / 1e3
        self.life = float(p["life_ms"]) / 1e3
        self.expected = frozenset(NMTState(s) for s in p["states"])
        self._reset(0.0)

    def _reset(self, now: float) -> None:
        self.requested: float | None = None  # the last request
        self.pending: float | None = None  # the first request not answered yet
        self.replied: float | None = None
        self.toggle: int | None = None
        self.toggle_error = False
        self.nmt: NMTState | None = None
        self.requests = 0
        self.replies = 0
        self.malformed = 0

    def request(self, now: float) -> None:
        self.requests += 1
        self.requested = now
        if self.pending is None:
            self.pending = now
        self.due = 0.0  # guard traffic is slow: look at every frame of it

    def reply(self, now: float, data: bytes) -> None:
        state = nmt_state(data)
        if state is None:
            self.malformed += 1
            return
        if state is NMTState.BOOTUP:  # not a reply: the node (re)started, its toggle with it
            self.toggle = None
            self.notices.append(Notice(self.id, now, "boot-up of a guarded node"))
            return
        toggle = data[0] >> 7
        self.toggle_error = self.toggle is not None and toggle == self.toggle
        if self.toggle_error:
            self.notices.append(Notice(self.id, now, f"guard reply toggle bit {toggle} repeated: "
                                                     "a reply lost or the node reset"))
        self.replies += 1
        self.toggle, self.nmt, self.replied, self.pending = toggle, state, now, None
        self.due = 0.0

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        late = self.pending + self.answer if self.pending is not None else INF
        silent = (self.requested if self.requested is not None else self.started) + self.life
        passed = sorted(t for t in (late, silent) if now > t)
        if passed:  # the earlier of the two is when it went wrong
            self.due = INF  # only a request or a reply ends it
            if passed[0] == late:
                return VIOLATED, f"no reply to the guard request of {ms(now - late + self.answer)} " \
                                 f"ago (answer within {ms(self.answer)})", late
            return VIOLATED, f"no guard request for {ms(now - silent + self.life)} (node life " \
                             f"time {ms(self.life)})", silent
        self.due = min(late, silent)
        if self.replied is None:
            return UNKNOWN, "waiting for a guard reply", now
        assert self.nmt is not None
        if self.toggle_error:
            return VIOLATED, f"guard reply toggle bit {self.toggle} repeated", self.replied
        if self.nmt not in self.expected:
            wanted = ", ".join(sorted(s.value for s in self.expected))
            return VIOLATED, f"NMT state {self.nmt.value}, expected {wanted}", self.replied
        return OK, f"{self.nmt.value}, replied {ms(now - self.replied)} ago", self.replied
