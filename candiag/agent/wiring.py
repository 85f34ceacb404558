"""From the sources to the observers: the event-channel sink and the
process-sample feed, each taking the agent's lock around the observers."""

from __future__ import annotations

import logging
import threading
from typing import Any, Callable, Mapping

from ..model.types import ConnectionType, Model, ObserverType
from ..monitor import Monitor
from ..observers import Calls, Conditional, Periodic, ProcessSample
from ..observers.base import ObserverLogic
from ..observers.process import ProcessObserver
from ..sources.channel import event_mismatch

logger = logging.getLogger(__name__)

Feed = Callable[[float], None]
CallFeed = Callable[[float, object], None]
#: an event feed and the observer's ``match`` (None: any payload is the event)
EventFeed = tuple[Feed, Any, str]


class ObserverSink:
    """A ChannelSink (candiag.sources.channel) that feeds the observers of
    one broker's events and calls."""

    def __init__(self, model: Model, logics: Mapping[str, ObserverLogic], lock: threading.Lock,
                 broker: str | None = None,
                 on_report: Callable[[str, dict], None] | None = None,
                 monitor: Monitor | None = None) -> None:
        self.lock = lock
        #: on a gap of the tap's own making, the observers it feeds are reset here
        self.monitor = monitor
        self.fed = fed_by(model, broker) if broker is not None else []
        self.broker = broker
        self.on_report = on_report or (lambda verb, fields: None)
        self.connected: bool | None = None
        self.malformed = 0
        self._warned_mismatch: set[str] = set()  # the observers whose mismatch was logged
        self.events: dict[str, list[EventFeed]] = {}
        self.requests: dict[str, list[CallFeed]] = {}
        self.responses: dict[str, list[CallFeed]] = {}
        for oid, spec in model.observers.items():
            logic = logics.get(oid)
            if logic is None or spec.connection is None:
                continue
            conn = model.connections[spec.connection]
            if conn.topic is None or (broker is not None and conn.via != broker):
                continue
            match = spec.params.get("match")
            if spec.type is ObserverType.PERIODIC_EVENT and isinstance(logic, Periodic):
                self.events.setdefault(conn.topic, []).append((logic.feed, match, oid))
            elif spec.type is ObserverType.CONDITIONAL_EVENT and isinstance(logic, Conditional):
                self.events.setdefault(conn.topic, []).append((logic.respond, match, oid))
                after = model.connections[spec.params["after"]]
                if after.topic is not None and after.type is ConnectionType.EVENT:
                    self.events.setdefault(after.topic, []).append((logic.trigger, None, oid))
            elif spec.type is ObserverType.PERIODIC_CALL and isinstance(logic, Calls):
                self.requests.setdefault(conn.topic, []).append(logic.request)
                self.responses.setdefault(conn.topic, []).append(logic.response)

    def on_event(self, now: float, topic: str, payload: bytes) -> None:
        """Feed the observers of ``topic``; one that states a ``match`` only
        with a payload that matches (else the message counts as malformed,
        once however many observers refuse it)."""
        feeds = self.events.get(topic)
        if not feeds:
            return
        refused = False
        with self.lock:
            for feed, match, oid in feeds:
                if match is not None:
                    reason = event_mismatch(payload, match)
                    if reason is not None:
                        refused = True
                        self._mismatch(oid, topic, reason)
                        continue
                feed(now)
            if refused:
                self.malformed += 1

    def _mismatch(self, oid: str, topic: str, reason: str) -> None:
        if oid in self._warned_mismatch:
            logger.debug("event not matching: observer=%s topic=%s reason=%s", oid, topic, reason)
            return
        self._warned_mismatch.add(oid)
        logger.warning("event not matching: broker=%s observer=%s topic=%s reason=%s (counted as"
                       " malformed, not as the event; further ones at DEBUG)", self.broker, oid,
                       topic, reason)

    def on_call_request(self, now: float, topic: str, corr_id: object) -> None:
        feeds = self.requests.get(topic)
        if feeds:
            with self.lock:
                for feed in feeds:
                    feed(now, corr_id)

    def on_call_response(self, now: float, topic: str, corr_id: object) -> None:
        feeds = self.responses.get(topic)
        if feeds:
            with self.lock:
                for feed in feeds:
                    feed(now, corr_id)

    def on_channel(self, now: float, connected: bool, reason: str) -> None:
        self.connected = connected
        self.on_report("channel up" if connected else "channel lost",
                       {"broker": self.broker, "reason": reason})

    def on_malformed(self, now: float, topic: str, reason: str) -> None:
        self.malformed += 1

    def on_gap(self, now: float, reason: str) -> None:
        """The tap lost the connection by a fault of its own: what its
        observers made of the gap is no evidence; they watch afresh."""
        if self.monitor is not None:
            with self.lock:
                self.monitor.reset(now, self.fed)
        self.on_report("channel gap", {"broker": self.broker, "reason": reason,
                                       "reset": list(self.fed) if self.monitor else []})


def fed_by(model: Model, source: str) -> list[str]:
    """The observers that a bus's or a broker's reader feeds: those of the
    connections it carries, a bus's own bus-state observer, the EMCY
    observers of its nodes and the foreign-frames twins of its periodic
    frames' observers."""
    out = []
    for oid, spec in model.observers.items():
        if spec.connection is not None:
            if model.connections[spec.connection].via == source:
                out.append(oid)
        elif spec.type is ObserverType.BUS_STATE and spec.component == source:
            out.append(oid)
        elif spec.type is ObserverType.EMCY and spec.component is not None and \
                model.components[spec.component].params.get("bus") == source:
            out.append(oid)
        elif spec.type is ObserverType.FOREIGN_FRAMES and \
                model.connections[str(spec.params["frame"])].via == source:
            out.append(oid)
    return out


def process_observers(model: Model, logics: Mapping[str, ObserverLogic]) -> dict[str, list[ProcessObserver]]:
    """Process observers by the service they watch."""
    out: dict[str, list[ProcessObserver]] = {}
    for oid, spec in model.observers.items():
        logic = logics.get(oid)
        if isinstance(logic, ProcessObserver) and spec.component is not None:
            out.setdefault(spec.component, []).append(logic)
    return out


def feed_samples(by_service: Mapping[str, list[ProcessObserver]], now: float,
                 samples: Mapping[str, ProcessSample | None]) -> None:
    """Each process observer its service's sample (one it holds already is
    passed over by the observer: :meth:`ProcessObserver.feed`)."""
    for service, observers in by_service.items():
        sample = samples.get(service)
        for observer in observers:
            observer.feed(now, sample)
