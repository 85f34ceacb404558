"""What a bus says about itself: per CAN id its gaps, data lengths and how
it follows SYNC or another frame; per CANopen node its heartbeats and NMT
states; the bus's error frames and its longest silence. Frames in
(python-can Message-like: ``timestamp``, ``arbitration_id``,
``is_extended_id``, ``is_error_frame``, ``is_remote_frame``, ``dlc``,
``data``), statistics out; memory bounded by the number of ids (at most
:data:`MAX_IDS`), never by the frame count.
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
SYNC_KEY = (canopen_ids.SYNC, False)
#: the times of an id's last frames, kept to measure how late an answer came
RING = 64
#: a frame that answers none of its trigger's frames this often in a row
#: (from its first) is no answer: another trigger is tried
TRY_FRAMES = 20

Key = tuple[int, bool]  # (CAN id, extended)


@dataclass
class Follow:
    """How an id answers the frames of one trigger id, as a conditional
    frame observer (``pair: none``) sees it: each of its frames answers
    every trigger frame since its last; the latency is from the earliest."""

    seen: int  # the trigger's frame count at this id's last frame
    segment: int  # the recording of that (-1: count from the recording's start)
    single: int = 0  # frames that answered exactly one trigger frame
    multi: int = 0  # frames that answered several (some went unanswered before it)
    extra: int = 0  # frames with no trigger frame since the last
    answered: int = 0  # trigger frames answered
    lost: int = 0  # frames whose earliest unanswered trigger is past the ring
    latency: GapStats = field(default_factory=GapStats)

    @property
    def judged(self) -> int:
        return self.single + self.multi + self.extra


@dataclass
class IdStats:
    """One CAN id: its gaps, its DLCs and how it follows SYNC and the one
    other id tried as its trigger."""

    cob_id: int
    extended: bool
    frames: int = 0
    first: float = 0.0
    last: float = 0.0
    gaps: GapStats = field(default_factory=GapStats)
    dlc: int | None = None
    dlc_varies: bool = False
    segment: int = 0  # the recording its last frame came from
    segment_start: int = 0  # its frame count when that recording began
    recent: deque[float] = field(default_factory=lambda: deque(maxlen=RING))
    follows: dict[Key, Follow] = field(default_factory=dict)  # SYNC and one other trigger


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
        self.ids: dict[Key, IdStats] = {}
        self.nodes: dict[int, NodeStats] = {}
        self.frames = 0
        self.error_frames = 0
        self.remote_frames = 0
        self.untracked = 0  # frames of ids past MAX_IDS
        self.out_of_order = 0
        self.read_notes: list[str] = []  # what the recordings' readers skipped
        self.first: float | None = None
        self.last = 0.0
        self.bus_gaps = GapStats()  # between any two frames: the bus's silences
        self.segment = 0
        self.peak_error_rate = 0  # error frames in the busiest second
        self._bus_last: float | None = None
        self._previous: IdStats | None = None  # the last data frame's id, in this recording
        self._duration = 0.0
        self._start = 0.0
        self._error_second = -1
        self._errors_this_second = 0

    @property
    def sync(self) -> IdStats | None:
        return self.ids.get(SYNC_KEY)

    def new_recording(self) -> None:
        """The frames that follow are of another recording: no gap, and no
        answer to a frame, spans the two."""
        self.segment += 1
        self._bus_last = None
        self._previous = None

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
                stats.segment, stats.segment_start = self.segment, stats.frames
            stats.last = ts
            if msg.dlc != stats.dlc:
                stats.dlc_varies = True
        if key != SYNC_KEY:
            self._answers(stats, ts)
        stats.frames += 1
        stats.recent.append(ts)
        self._previous = stats
        cob = key[0]
        if not key[1] and HEARTBEAT_LOW <= cob <= HEARTBEAT_HIGH:
            node = self._node(cob - 0x700)
            if msg.dlc >= 1:
                node.add_state(msg.data[0] & 0x7F)  # bit 7: a node-guarding answer's toggle
        elif not key[1] and EMCY_LOW <= cob <= EMCY_HIGH:
            self._node(cob - 0x080).emcy += 1

    def _answers(self, stats: IdStats, ts: float) -> None:
        """This frame as the answer to SYNC and to the one other trigger
        tried for its id (the frame before it, when it had none: a trigger
        that it failed to answer in its first :data:`TRY_FRAMES` frames is
        dropped for the next)."""
        follows = stats.follows
        if SYNC_KEY not in follows and SYNC_KEY in self.ids:
            follows[SYNC_KEY] = Follow(0, -1)
        previous = self._previous
        if len(follows) < (2 if SYNC_KEY in follows else 1) and previous is not None \
                and previous is not stats and (previous.cob_id, previous.extended) != SYNC_KEY:
            follows[(previous.cob_id, previous.extended)] = Follow(previous.frames - 1, self.segment)
        for trigger_key, follow in list(follows.items()):
            self._answer(follow, self.ids[trigger_key], ts)
            if trigger_key != SYNC_KEY and follow.judged == TRY_FRAMES \
                    and follow.extra + follow.answered - follow.single - follow.multi > TRY_FRAMES // 10:
                del follows[trigger_key]  # frames without a trigger, or triggers without a frame

    def _answer(self, f: Follow, trigger: IdStats, ts: float) -> None:
        if f.segment != self.segment:
            f.segment = self.segment
            f.seen = trigger.segment_start if trigger.segment == self.segment else trigger.frames
        pending = trigger.frames - f.seen
        f.seen = trigger.frames
        if pending <= 0:
            f.extra += 1
            return
        f.answered += pending
        if pending == 1:
            f.single += 1
        else:
            f.multi += 1
        if pending > len(trigger.recent):
            f.lost += 1
            return
        f.latency.add(ts - trigger.recent[-pending])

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
