"""Frames to observers (pure): the per-bus router that live monitoring and
replay both drive.

Each frame goes to the observers that want it in constant time: handlers are
indexed by (CAN id, extended); masked connections are matched once per new
id and the result cached. Error frames go to the bus-state observers. A frame
is any object with python-can's ``Message`` attributes (``arbitration_id``,
``is_extended_id``, ``is_error_frame``, ``is_remote_frame``, ``dlc``,
``data``, ``is_fd``). Malformed frames are counted by the observer that
rejects them; unknown ids are only counted.
"""

from __future__ import annotations

from bisect import bisect_left
from typing import Any, Callable

from ..model import canopen_ids
from ..model.types import SIGNAL_OBSERVERS, Kind, Model, ObserverType
from .base import ObserverLogic
from .busstate import BusState, decode_error_frame
from .cadence import ForeignFrames
from .canopen import Emcy, Heartbeat, NodeGuard
from .signals import SignalObserver
from .timing import Conditional, Periodic

#: what a handler's feed is given after ``now``: nothing, the frame's data,
#: its DLC, its SDO key (:func:`_sdo_key`)
NOW, DATA, DLC, SDO = range(4)
#: (feed, what it is given), dispatched by the route: a lambda per handler
#: that adapted (now, msg) to the feed was a Python call more per handler
#: (some 50 ns a frame of the route's 2.1 µs on the demo's traffic, warm)
Handler = tuple[Callable[..., None], int]

#: CAN ids counted one by one at most (a bus or a log with ever new 29-bit
#: ids must not grow memory); frames of further ids count in ``other_ids``
MAX_IDS = 4096
#: bit-stuffing estimate: half of the worst case (one stuff bit per 4 bits
#: of the stuffed fields), see FrameStats.bits
STUFF_FACTOR = 0.5


def _sdo_key(msg: Any) -> tuple[int, ...]:
    data = msg.data
    return tuple(data[1:4]) if len(data) >= 4 else ()


#: upper bounds (s) of the frame gap histogram's buckets: 1 ms to 10 s
GAP_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class GapHistogram:
    """The gaps between frames of one watched id, bucketed (not cumulative:
    ``counts[i]`` is the gaps in (GAP_BUCKETS_S[i-1], GAP_BUCKETS_S[i]], the
    last the gaps above every bound). Never reset: it feeds a counter."""

    __slots__ = ("counts", "sum_s")

    def __init__(self) -> None:
        self.counts = [0] * (len(GAP_BUCKETS_S) + 1)
        self.sum_s = 0.0

    def observe(self, gap: float) -> None:
        self.counts[bisect_left(GAP_BUCKETS_S, gap)] += 1
        self.sum_s += gap

    def to_json(self) -> dict:
        cumulative, buckets = 0, []
        for bound, count in zip((*GAP_BUCKETS_S, "+Inf"), self.counts):
            cumulative += count
            buckets.append([bound, cumulative])
        return {"buckets": buckets, "count": cumulative, "sum_s": round(self.sum_s, 6)}


class FrameStats:
    """Counts for the health report: per id frames, first and last seen,
    the bits on the wire (for bus load), and the gap histograms of the
    watched exact ids."""

    def __init__(self) -> None:
        self.per_id: dict[int, list[float]] = {}  # id -> [count, first, last]
        self.gaps: dict[int, GapHistogram] = {}
        #: error frames by class since the start (the bus-state observer's
        #: own counts start again at each reset)
        self.error_classes: dict[str, int] = {}
        self.frames = 0
        self.bits = 0.0
        self.error_frames = 0
        self.remote_frames = 0
        self.fd_frames = 0
        self.unwatched = 0
        self.other_ids = 0  # frames of ids past MAX_IDS

    @staticmethod
    def bits_of(dlc: int, extended: bool) -> float:
        """Bits of a classic frame on the wire: 47 (11-bit id) or 67 (29-bit
        id) + 8 per data byte, plus STUFF_FACTOR of the worst-case stuff bits
        over SOF..CRC (34 or 54 + 8n bits, one per 4)."""
        n = min(dlc, 8)
        stuffed = (54 if extended else 34) + 8 * n
        return (67 if extended else 47) + 8 * n + STUFF_FACTOR * ((stuffed - 1) // 4)

    def load_percent(self, bitrate: int, seconds: float) -> float:
        return 100.0 * self.bits / (bitrate * seconds) if seconds > 0 else 0.0


#: FrameStats.bits_of by [extended][dlc] (a lookup on the hot path, not a call)
_BITS = tuple(tuple(FrameStats.bits_of(dlc, ext) for dlc in range(65)) for ext in (False, True))


class FrameRouter:
    """Routes one bus's frames to the observers of ``logics``."""

    def __init__(self, model: Model, bus: str, logics: dict[str, ObserverLogic]) -> None:
        self.model = model
        self.bus = bus
        self.stats = FrameStats()
        self._exact: dict[tuple[int, bool], list[Handler]] = {}
        self._masked: list[tuple[int, int, bool, Handler]] = []
        self._cache: dict[tuple[int, bool], list[Handler]] = {}
        #: remote frames (RTR) that an observer wants: node guard requests
        self._remote: dict[tuple[int, bool], list[Callable[[float], None]]] = {}
        self.bus_observers: list[BusState] = []
        self._build(logics)
        self.watched_ids = sorted({key for key in self._exact} | {(i, e) for i, _, e, _ in self._masked})
        # a bounded set: the model's exact ids, never an id seen on the wire
        self.stats.gaps = {cob_id: GapHistogram() for cob_id, _ext in self._exact}

    # -- building the index ------------------------------------------------
    def _add(self, cob_id: int, mask: int | None, extended: bool, handler: Handler) -> None:
        if mask is None or mask == (0x1FFFFFFF if extended else 0x7FF):
            self._exact.setdefault((cob_id, extended), []).append(handler)
        else:
            self._masked.append((cob_id & mask, mask, extended, handler))

    def _build(self, logics: dict[str, ObserverLogic]) -> None:
        model = self.model
        for oid, spec in model.observers.items():
            logic = logics.get(oid)
            if logic is None:
                continue
            if spec.type is ObserverType.BUS_STATE and spec.component == self.bus:
                assert isinstance(logic, BusState)
                logic.bitrate = float(model.components[self.bus].params.get("bitrate") or 0) or None
                logic.stats = self.stats
                self.bus_observers.append(logic)
                continue
            if spec.type is ObserverType.EMCY:
                node = model.components[spec.component or ""]
                if node.params.get("bus") == self.bus:
                    assert isinstance(logic, Emcy)
                    self._add(canopen_ids.cob_id("emcy", node.params["node_id"]), None, False,
                              (logic.feed, DATA))
                continue
            if spec.type is ObserverType.FOREIGN_FRAMES:  # on the foreign transmitter, fed a frame's
                conn = model.connections[str(spec.params["frame"])]
                if conn.via == self.bus and conn.cob_id is not None:
                    assert isinstance(logic, ForeignFrames)
                    self._add(conn.cob_id, conn.mask, conn.extended, (logic.feed, NOW))
                    if logic.node is not None:  # and the producing node's heartbeats
                        node_id = model.components[logic.node].params["node_id"]
                        self._add(canopen_ids.hb_cob_id(node_id), None, False,
                                  (logic.heartbeat, DATA))
                continue
            if spec.connection is None:
                continue
            conn = model.connections[spec.connection]
            if conn.via != self.bus or conn.cob_id is None:
                continue
            if spec.type is ObserverType.PERIODIC_FRAME:
                assert isinstance(logic, Periodic)
                self._add(conn.cob_id, conn.mask, conn.extended, (logic.feed, DLC))
            elif spec.type in SIGNAL_OBSERVERS:  # decodes its signal: only its frames reach it
                assert isinstance(logic, SignalObserver)
                self._add(conn.cob_id, conn.mask, conn.extended, (logic.feed, DATA))
            elif spec.type is ObserverType.NODE_GUARD:
                assert isinstance(logic, NodeGuard)
                self._add(conn.cob_id, None, False, (logic.reply, DATA))
                self._remote.setdefault((conn.cob_id, False), []).append(logic.request)
            elif spec.type is ObserverType.HEARTBEAT:
                assert isinstance(logic, Heartbeat)
                self._add(conn.cob_id, None, False, (logic.feed, DATA))
            elif spec.type is ObserverType.CONDITIONAL_FRAME:
                assert isinstance(logic, Conditional)
                after = model.connections[spec.params["after"]]
                given = SDO if spec.params.get("pair") == "sdo" else NOW
                self._add(conn.cob_id, conn.mask, conn.extended, (logic.respond, given))
                if after.cob_id is not None and after.via == self.bus:
                    self._add(after.cob_id, after.mask, after.extended, (logic.trigger, given))

    def _lookup(self, key: tuple[int, bool]) -> list[Handler]:
        handlers = list(self._exact.get(key, ()))
        cob_id, extended = key
        for value, mask, ext, handler in self._masked:
            if ext == extended and cob_id & mask == value:
                handlers.append(handler)
        if len(self._cache) < 65536:
            self._cache[key] = handlers
        return handlers

    # -- the hot path --------------------------------------------------------
    def route(self, now: float, msg: Any) -> None:
        stats = self.stats
        if msg.is_error_frame:
            stats.error_frames += 1
            err = decode_error_frame(msg.arbitration_id, bytes(msg.data))
            classes = stats.error_classes
            for name in err.classes:
                classes[name] = classes.get(name, 0) + 1
            for bus in self.bus_observers:
                bus.error_frame(now, err)
            return
        stats.frames += 1
        extended = msg.is_extended_id
        try:
            bits = _BITS[extended][msg.dlc]
        except IndexError:  # a DLC over 64 from a broken log
            bits = FrameStats.bits_of(msg.dlc, extended)
        stats.bits += bits
        for bus in self.bus_observers:
            bus.last_frame = now
            if bus.bus_off_at is not None:
                bus.frame(now)
        cob_id = msg.arbitration_id
        key = (cob_id, extended)
        entry = stats.per_id.get(cob_id)
        if entry is None:
            if len(stats.per_id) < MAX_IDS:
                stats.per_id[cob_id] = [1, now, now]
            else:
                stats.other_ids += 1
        else:
            gaps = stats.gaps.get(cob_id)
            if gaps is not None:
                gaps.observe(now - entry[2])
            entry[0] += 1
            entry[2] = now
        if msg.is_remote_frame:
            stats.remote_frames += 1
            for request in self._remote.get(key, ()):
                request(now)
            return
        if msg.is_fd:
            stats.fd_frames += 1
        handlers = self._cache.get(key)
        if handlers is None:
            handlers = self._lookup(key)
        if not handlers:
            stats.unwatched += 1
            return
        for feed, given in handlers:
            if given == DATA:
                feed(now, msg.data)
            elif given == NOW:
                feed(now)
            elif given == DLC:
                feed(now, msg.dlc)
            else:
                feed(now, _sdo_key(msg))

    def interface_down(self, now: float, down: bool) -> None:
        for bus in self.bus_observers:
            bus.interface_down(now, down)


def routers_for(model: Model, logics: dict[str, ObserverLogic]) -> dict[str, FrameRouter]:
    return {cid: FrameRouter(model, cid, logics)
            for cid, comp in model.components.items() if comp.kind is Kind.BUS}
