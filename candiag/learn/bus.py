"""What a bus says about itself: per CAN id its gaps, data lengths and how
it follows SYNC; per CANopen node its heartbeats and NMT states; the bus's
error frames and its longest silence. Frames in (python-can Message-like:
``timestamp``, ``arbitration_id``, ``is_extended_id``, ``is_error_frame``,
``is_remote_frame``, ``dlc``, ``data``), statistics out; memory bounded by
the number of ids (at most :data:`MAX_IDS`), never by the frame count.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from ..model import canopen_ids
from ..model.types import NMTState
from .stats import GapStats

#: ids tracked on one bus; frames of further ids are only counted
MAX_IDS = 4096
HEARTBEAT_LOW, HEARTBEAT_HIGH = 0x701, 0x77F
EMCY_LOW, EMCY_HIGH = 0x081, 0x0FF
#: SYNC times kept to measure how late an answer came
SYNC_RING = 64


@dataclass
class IdStats:
    """One CAN id: its gaps, its DLCs and, once SYNC is on the bus, the
    SYNC cycles it answered (the first frame of the id after a SYNC)."""

    cob_id: int
    extended: bool
    frames: int = 0
    first: float = 0.0
    last: float = 0.0
    gaps: GapStats = field(default_factory=GapStats)
    dlc: int | None = None
    dlc_varies: bool = False
    segment: int = 0  # the recording its last frame came from
    sync_seen: int = 0  # the SYNC count at its last frame (or at its recording's start)
    cycle_segment: int = -1  # the recording of that
    single: int = 0  # frames that answered exactly one SYNC (the first after it)
    multi: int = 0  # frames that answered several (SYNCs went unanswered before it)
    extra: int = 0  # frames with no SYNC since its last
    syncs_answered: int = 0  # SYNCs answered by its frames
    lost: int = 0  # frames whose earliest unanswered SYNC is past the ring
    latency: GapStats = field(default_factory=GapStats)  # earliest unanswered SYNC -> frame

@dataclass
class NodeStats:
    """A CANopen node heard on its heartbeat id (0x700 + node_id)."""

    node_id: int
    heartbeats: int = 0
    bootups: int = 0
    states: dict[NMTState, int] = field(default_factory=dict)  # every state heard, counted
    steady: set[NMTState] = field(default_factory=set)  # states heard since it was first operational
    operational: bool = False
    emcy: int = 0  # EMCY frames heard from it

    def add_state(self, code: int) -> None:
        self.heartbeats += 1
        try:
            state = NMTState.from_code(code)
        except ValueError:
            return
        if state is NMTState.BOOTUP:
            self.bootups += 1
        self.states[state] = self.states.get(state, 0) + 1
        if state is NMTState.OPERATIONAL:
            self.operational = True
        if self.operational:
            self.steady.add(state)


class BusLearner:
    """Feed it a bus's frames in time order (:meth:`feed`); read ``ids``,
    ``nodes``, ``sync`` and the bus-wide counters."""

    def __init__(self) -> None:
        self.ids: dict[tuple[int, bool], IdStats] = {}
        self.nodes: dict[int, NodeStats] = {}
        self.frames = 0
        self.error_frames = 0
        self.remote_frames = 0
        self.untracked = 0  # frames of ids past MAX_IDS
        self.out_of_order = 0
        self.first: float | None = None
        self.last = 0.0
        self.bus_gaps = GapStats()  # between any two frames: the bus's silences
        self.sync_count = 0
        self.last_sync: float | None = None  # in this recording
        self.sync_times: deque[float] = deque(maxlen=SYNC_RING)
        self._recording_syncs = 0  # the SYNC count at the recording's start
        self.segment = 0
        self._bus_last: float | None = None
        self.peak_error_rate = 0  # error frames in the busiest second
        self._duration = 0.0
        self._start = 0.0
        self._error_second = -1
        self._errors_this_second = 0

    @property
    def sync(self) -> IdStats | None:
        return self.ids.get((canopen_ids.SYNC, False))

    def new_recording(self) -> None:
        """The frames that follow are of another recording: no gap, no
        SYNC cycle spans the two."""
        self.segment += 1
        self.last_sync = None
        self._recording_syncs = self.sync_count
        self._bus_last = None

    @property
    def duration(self) -> float:
        """The time covered by the recordings (each from its first frame to its last)."""
        return self._duration + (0.0 if self._bus_last is None else self._bus_last - self._start)

    def feed(self, msg: Any) -> None:
        ts = float(msg.timestamp)
        last = self._bus_last
        if last is None:
            if self.first is not None:
                self._duration += self.last - self._start
            self._start = ts
            if self.first is None:
                self.first = ts
        elif ts < last:  # out of order in the log: time kept monotonic, as replay does
            self.out_of_order += 1
            ts = last
        else:
            self.bus_gaps.add(ts - last)
        self._bus_last = self.last = ts
        self.frames += 1
        if msg.is_error_frame:
            self._error(ts)
            return
        if msg.is_remote_frame:  # requests (node guarding, RTR): not a producer's own frame
            self.remote_frames += 1
            return
        key = (msg.arbitration_id, bool(msg.is_extended_id))
        stats = self.ids.get(key)
        if stats is None:
            if len(self.ids) >= MAX_IDS:
                self.untracked += 1
                return
            stats = self.ids[key] = IdStats(key[0], key[1], first=ts, last=ts, dlc=msg.dlc,
                                            segment=self.segment)
        else:
            if stats.segment == self.segment:
                stats.gaps.add(ts - stats.last)
            else:
                stats.segment = self.segment
            stats.last = ts
            if msg.dlc != stats.dlc:
                stats.dlc_varies = True
        stats.frames += 1
        cob = key[0]
        if key[1]:
            self._cycle(stats, ts)
        elif cob == canopen_ids.SYNC:
            self.sync_count += 1
            self.last_sync = ts
            self.sync_times.append(ts)
        else:
            self._cycle(stats, ts)
            if HEARTBEAT_LOW <= cob <= HEARTBEAT_HIGH:
                node = self._node(cob - 0x700)
                if msg.dlc >= 1:
                    node.add_state(msg.data[0])
            elif EMCY_LOW <= cob <= EMCY_HIGH:
                self._node(cob - 0x080).emcy += 1

    def _cycle(self, stats: IdStats, ts: float) -> None:
        """What the conditional observer (pair none) would see: this frame
        answers every SYNC since the id's last frame; its latency is from
        the earliest of them."""
        if self.last_sync is None:
            return
        if stats.cycle_segment != self.segment:
            stats.cycle_segment, stats.sync_seen = self.segment, self._recording_syncs
        pending = self.sync_count - stats.sync_seen
        stats.sync_seen = self.sync_count
        if pending == 0:
            stats.extra += 1
            return
        stats.syncs_answered += pending
        if pending == 1:
            stats.single += 1
        else:
            stats.multi += 1
        back = pending - 1  # the earliest unanswered SYNC, counted back from the last
        if back >= len(self.sync_times):
            stats.lost += 1
            return
        stats.latency.add(ts - self.sync_times[-1 - back])

    def _node(self, node_id: int) -> NodeStats:
        node = self.nodes.get(node_id)
        if node is None:
            node = self.nodes[node_id] = NodeStats(node_id)
        return node

    def _error(self, ts: float) -> None:
        self.error_frames += 1
        second = math.floor(ts)
        if second != self._error_second:
            self._error_second, self._errors_this_second = second, 0
        self._errors_this_second += 1
        self.peak_error_rate = max(self.peak_error_rate, self._errors_this_second)
