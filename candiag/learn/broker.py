"""What the event channel says about itself: per topic the gaps between
its messages; per call (``<topic>/request`` and ``<topic>/response`` with a
correlation ``"id"``, docs/event-channel.md) the gaps between requests and
how soon each is answered. Messages with their time in, a
:class:`~candiag.learn.draft.LearnedBroker` out; pure."""

from __future__ import annotations

import json

from .records import LearnedBroker, LearnedCall, LearnedTopic

REQUEST, RESPONSE = "/request", "/response"
#: requests waiting for their answer, at most (the oldest are forgotten)
MAX_PENDING = 10_000
#: topics learned, at most (further ones are counted)
MAX_TOPICS = 1_000


def _call_id(payload: bytes) -> str | int | None:
    try:
        data = json.loads(payload)
    except (ValueError, UnicodeDecodeError):
        return None
    if not isinstance(data, dict):
        return None
    cid = data.get("id")
    return cid if isinstance(cid, (str, int)) and not isinstance(cid, bool) else None


class BrokerLearner:
    def __init__(self, host: str, port: int) -> None:
        self.broker = LearnedBroker(host, port, 0.0)
        self.untracked = 0
        self._pending: dict[tuple[str, str | int], float] = {}

    def message(self, now: float, topic: str, payload: bytes) -> None:
        for suffix in (REQUEST, RESPONSE):
            if topic.endswith(suffix) and len(topic) > len(suffix):
                self._call(now, topic[:-len(suffix)], suffix, payload)
                return
        events = self.broker.events
        t = events.get(topic)
        if t is None:
            if len(events) + len(self.broker.calls) >= MAX_TOPICS:
                self.untracked += 1
                return
            t = events[topic] = LearnedTopic(topic)
        if t.last is not None:
            t.gaps.add(max(0.0, now - t.last))
        t.last = now
        t.messages += 1

    def _call(self, now: float, topic: str, suffix: str, payload: bytes) -> None:
        calls = self.broker.calls
        c = calls.get(topic)
        if c is None:
            if len(self.broker.events) + len(calls) >= MAX_TOPICS:
                self.untracked += 1
                return
            c = calls[topic] = LearnedCall(topic)
        cid = _call_id(payload)
        if suffix == REQUEST:
            if c.last is not None:
                c.requests.add(max(0.0, now - c.last))
            c.last = now
            c.calls += 1
            if cid is not None:
                if len(self._pending) >= MAX_PENDING:
                    self._pending.pop(next(iter(self._pending)))
                self._pending[(topic, cid)] = now
        elif cid is not None:
            asked = self._pending.pop((topic, cid), None)
            if asked is not None:
                c.answered += 1
                c.answers.add(max(0.0, now - asked))
