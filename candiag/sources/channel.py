"""The software's event channel, middleware-neutral: what a tap is, what it
feeds, and the call convention (docs/event-channel.md).

A :class:`ChannelTap` watches the topics the model's observers name and
never publishes on them. It feeds a :class:`ChannelSink` from its own
thread, each call stamped with ``now`` from the tap's injected monotonic
clock. An event is one message on its topic; a call is a message on
``<topic>/request`` answered on ``<topic>/response``, both carrying the same
correlation id ``"id"`` in a JSON object; an observer may ask more of an
event's payload (its ``match``: :func:`event_mismatch`). This module is
pure (standard library and candiag only): the MQTT tap is in ``mqtt.py``;
a ROS 2 or ZeroMQ tap would sit beside it and use :func:`correlation_id`,
:func:`call_pair` and :func:`watched_topics` too.
"""

from __future__ import annotations

import json
from typing import Any, Mapping, Protocol, Sequence, Union, runtime_checkable

from ..model.types import ConnectionType, Model

#: A call's correlation id: the ``"id"`` of its request and response.
CorrId = Union[str, int]

REQUEST_SUFFIX = "/request"
RESPONSE_SUFFIX = "/response"


@runtime_checkable
class ChannelSink(Protocol):
    """What a tap feeds. Called from the tap's thread, one call at a time;
    ``now`` is the tap's clock at the message's arrival. An implementation
    should return quickly; what it raises is logged and counted by the tap,
    never passed on."""

    def on_event(self, now: float, topic: str, payload: bytes) -> None:
        """A message on an event topic (payload as received)."""

    def on_call_request(self, now: float, topic: str, corr_id: CorrId) -> None:
        """A request of the call ``topic`` (the call's topic, no suffix)."""

    def on_call_response(self, now: float, topic: str, corr_id: CorrId) -> None:
        """A response of the call ``topic`` (the call's topic, no suffix)."""

    def on_channel(self, now: float, connected: bool, reason: str) -> None:
        """The channel went up (subscribed) or down; once per transition."""

    def on_malformed(self, now: float, topic: str, reason: str) -> None:
        """A call message without a usable id, skipped (``topic`` as
        received, with its suffix)."""

    def on_gap(self, now: float, reason: str) -> None:
        """The channel is up again after a loss the tap caused itself
        (``reason``: a fault of the tap's own, not the channel's): what came
        meanwhile was not seen, and that is no evidence against the channel
        or its producers. Called right after ``on_channel(now, True, ...)``."""


@runtime_checkable
class ChannelTap(Protocol):
    """A passive watcher of one event channel."""

    def start(self) -> None:
        """Begin watching in the tap's own thread; returns at once (the
        channel need not be reachable yet: the sink hears when it is)."""

    def stop(self) -> None:
        """Stop watching and join the tap's thread. Reports nothing to the
        sink. Idempotent."""

    def stats(self) -> dict[str, int]:
        """Counters since construction (see the implementation)."""

    @property
    def horizon(self) -> float:
        """The tap's clock time up to which everything received has been
        fed (the agent evaluates the channel's observers there)."""

    def flush(self) -> None:
        """Feed what waits now rather than at the end of a batching wait."""


def call_pair(topic: str) -> tuple[str, str]:
    """The request and response topics of the call ``topic``."""
    return topic + REQUEST_SUFFIX, topic + RESPONSE_SUFFIX


#: json.loads' own C scanner, called directly for the common payload (below)
_DECODER = json.JSONDecoder()
_WHITESPACE = json.decoder.WHITESPACE.match


def json_object(payload: bytes) -> dict:
    """A payload as a JSON object (UTF-8). Raises ``ValueError`` whose
    message is the reason when it is not one: not JSON, not an object.

    The common case, a UTF-8 object with at most whitespace after it, is
    read by one call of the scanner ``json.loads`` uses, without its layers
    in Python around it (the tap reads every call message: most of what
    the robot's channel carries); anything else, every error included,
    goes through ``json.loads`` for its exact result and message."""
    if payload[:1] == b"{" and payload[1:2] != b"\x00":  # (json.loads: UTF-8 then)
        try:
            text = payload.decode("utf-8")
            doc, end = _DECODER.scan_once(text, 0)
        except (ValueError, StopIteration):  # (UnicodeDecodeError, JSONDecodeError)
            pass
        else:
            if end == len(text) or _WHITESPACE(text, end).end() == len(text):
                return doc
    try:
        doc = json.loads(payload)
    except (ValueError, TypeError) as exc:  # UnicodeDecodeError is a ValueError
        raise ValueError(f"not JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"not a JSON object: {type(doc).__name__}")
    return doc


def correlation_id(payload: bytes) -> CorrId:
    """The ``"id"`` of a call payload (a JSON object, UTF-8). Raises
    ``ValueError`` whose message is the reason when there is none: not JSON,
    not an object, no id, or an id that is neither a string nor an integer
    (booleans and floats are refused)."""
    doc = json_object(payload)
    if "id" not in doc:
        raise ValueError("no id")
    corr_id = doc["id"]
    if isinstance(corr_id, bool) or not isinstance(corr_id, (str, int)):
        raise ValueError(f"id is neither a string nor an integer: {corr_id!r}")
    return corr_id


def event_mismatch(payload: bytes, match: Mapping[str, Any] | Sequence[str]) -> str | None:
    """Why an event's ``payload`` is not what an observer's ``match`` asks
    for (a mapping: those fields with those values; a list: those fields
    there), or None when it is. A value matches only a JSON value of the
    same kind (``true`` is not ``1``)."""
    try:
        doc = json_object(payload)
    except ValueError as exc:
        return str(exc)
    if isinstance(match, Mapping):
        for name, want in match.items():
            if name not in doc:
                return f"no {name}"
            got = doc[name]
            if got != want or isinstance(got, bool) != isinstance(want, bool):
                return f"{name} is {json.dumps(got)}, expected {json.dumps(want)}"
        return None
    for name in match:
        if name not in doc:
            return f"no {name}"
    return None


def watched_topics(model: Model, broker: str | None = None) -> tuple[list[str], list[str]]:
    """What a tap must watch for ``model``: the event topics and the call
    topics (without suffix) of every event or call connection an observer
    names (its target, or a conditional observer's ``after``), in the
    model's order, each once. ``broker`` keeps only the connections carried
    ``via`` that broker. Connections without a ``topic`` are not on a
    channel and are left out."""
    named: dict[str, None] = {}
    for observer in model.observers.values():
        for conn_id in (observer.connection, observer.params.get("after")):
            if isinstance(conn_id, str):
                named[conn_id] = None
    events: dict[str, None] = {}
    calls: dict[str, None] = {}
    for conn in model.connections.values():
        if conn.id not in named or conn.topic is None:
            continue
        if broker is not None and conn.via != broker:
            continue
        if conn.type is ConnectionType.EVENT:
            events[conn.topic] = None
        elif conn.type is ConnectionType.CALL:
            calls[conn.topic] = None
    return list(events), list(calls)
