"""The health report on the robot's broker, for fleet managers
(``candiag run --publish-health TOPIC``).

A client connection of its own (paho), never the passive tap's: the tap
only reads, and what it watches is not touched. The report goes out as a
retained JSON message on each change (the verdict, what is violated or
unknown, the agent's phase, the abnormal and given-up components, the
repairs) and at a period; the connection's last will, retained on the same
topic, says the agent is offline, and a clean exit says so too.

Two shapes: ``report`` (the object of ``candiag status --json`` with
``"online": true``) and ``vda5050`` (the ``errors`` array of a VDA 5050
state message, :func:`vda5050_errors`, for the AGV's own VDA 5050 client
to merge into its state).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from datetime import datetime, timezone
from typing import Any, Callable

from ..errors import CandiagError

logger = logging.getLogger(__name__)

FORMATS = ("report", "vda5050")
#: after a change, this long for more changes to come with it
COALESCE_S = 0.05


def offline_message(model: str, fmt: str) -> dict:
    if fmt == "vda5050":
        return {"online": False, "errors": [{
            "errorType": "candiagOffline", "errorLevel": "WARNING",
            "errorReferences": [{"referenceKey": "model", "referenceValue": model}],
            "errorDescription": "the candiag agent is offline: the robot is not watched"}]}
    return {"model": model, "online": False, "healthy": False}


def vda5050_errors(report: dict) -> list[dict]:
    """The report as VDA 5050 ``errors``: a permanent fault (given up) is
    FATAL, a component being repaired and a violated observer are WARNINGs.
    References name the component (``componentId``, ``componentKind``) or
    the observer (``observerId``, ``observerType``)."""
    agent = report.get("agent") or {}
    kinds = report.get("components") or {}
    errors = []
    for comp in agent.get("given_up") or ():
        errors.append(_error("componentPermanentFault", "FATAL", _component(comp, kinds),
                             f"{comp}: repairs given up (rate limit), safe state requested"))
    for comp in agent.get("abnormal") or ():
        if comp in (agent.get("given_up") or ()):
            continue
        errors.append(_error("componentAbnormal", "WARNING", _component(comp, kinds),
                             f"{comp}: diagnosed abnormal, agent {agent.get('phase', '?')}"))
    for o in report.get("observers") or ():
        if o["state"] == "violated":
            errors.append(_error("observerViolated", "WARNING",
                                 [{"referenceKey": "observerId", "referenceValue": o["id"]},
                                  {"referenceKey": "observerType", "referenceValue": o["type"]}],
                                 f"{o['id']}: {o['detail']}"))
    return errors


def _component(comp: str, kinds: dict) -> list[dict]:
    refs = [{"referenceKey": "componentId", "referenceValue": comp}]
    if comp in kinds:
        refs.append({"referenceKey": "componentKind", "referenceValue": kinds[comp]})
    return refs


def _error(kind: str, level: str, refs: list[dict], text: str) -> dict:
    return {"errorType": kind, "errorLevel": level, "errorReferences": refs,
            "errorDescription": text}


def digest(report: dict) -> tuple:
    """What counts as a change of the report (not ages, rates, counts)."""
    agent = report.get("agent") or {}
    return (report.get("healthy"), tuple(report.get("violated") or ()),
            tuple(report.get("unknown") or ()), agent.get("phase"),
            tuple(agent.get("abnormal") or ()), tuple(agent.get("given_up") or ()),
            json.dumps(agent.get("repairs") or {}, sort_keys=True),
            tuple(sorted((b, bool(c.get("connected"))) for b, c in (report.get("channel") or {}).items())))


def message(report: dict, fmt: str) -> dict:
    if fmt == "vda5050":
        return {"online": True, "healthy": bool(report.get("healthy")),
                "timestamp": datetime.now(timezone.utc).isoformat(timespec="milliseconds")
                .replace("+00:00", "Z"),
                "errors": vda5050_errors(report)}
    return {**report, "online": True}


class HealthPublisher:
    """Publishes ``report()`` on ``topic``: at :meth:`poke` when it changed,
    and every ``period_s`` in any case."""

    def __init__(self, host: str, port: int, topic: str, report: Callable[[], dict], *,
                 model: str, fmt: str = "report", period_s: float = 10.0,
                 keepalive_s: int = 5, client_id: str | None = None) -> None:
        import paho.mqtt.client as paho
        from paho.mqtt.enums import CallbackAPIVersion

        check_topic(topic)
        if fmt not in FORMATS:
            raise CandiagError(f"unknown health format {fmt!r}; known: {', '.join(FORMATS)}")
        self.host, self.port, self.topic = host, port, topic
        self.report, self.fmt, self.period_s, self.model = report, fmt, period_s, model
        self.published = 0
        self._last: tuple | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.client = paho.Client(CallbackAPIVersion.VERSION2,
                                  client_id=client_id or f"candiag-health-{model}",
                                  clean_session=True)
        self.client.will_set(topic, json.dumps(offline_message(model, fmt)), qos=1, retain=True)
        self.client.reconnect_delay_set(0.1, 2.0)
        self.client.on_connect = self._on_connect
        self._keepalive = keepalive_s

    def start(self) -> None:
        self.client.connect_async(self.host, self.port, keepalive=self._keepalive)
        self.client.loop_start()  # paho's thread: connects, reconnects, sends
        self._thread = threading.Thread(target=self._run, name="health-publisher", daemon=True)
        self._thread.start()

    def _on_connect(self, _client: Any, _userdata: Any, _flags: Any, reason: Any,
                    _props: Any = None) -> None:
        if not getattr(reason, "is_failure", False):
            self._last = None  # a broker restarted without persistence lost the retained one
            self._wake.set()

    def poke(self) -> None:
        """Something happened: publish if the report changed."""
        self._wake.set()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Say offline (retained) and disconnect cleanly."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
        if self.client.is_connected():
            info = self.client.publish(self.topic, json.dumps(offline_message(self.model, self.fmt)),
                                       qos=1, retain=True)
            try:
                info.wait_for_publish(timeout=timeout_s)
            except (RuntimeError, ValueError):
                logger.warning("health offline message not sent: topic=%s", self.topic)
        self.client.disconnect()
        self.client.loop_stop()

    def _run(self) -> None:
        next_period = 0.0
        while not self._stop.is_set():
            self._wake.wait(timeout=max(0.0, next_period - time.monotonic()))
            if self._stop.is_set():
                return
            if self._wake.is_set():
                self._wake.clear()
                self._stop.wait(COALESCE_S)  # the rest of a burst of events
                self._wake.clear()
            now = time.monotonic()
            try:
                report = self.report()
            except Exception:  # noqa: BLE001 - the publisher must not die
                logger.exception("health report failed")
                continue
            key = digest(report)
            if key == self._last and now < next_period:
                continue
            if not self.client.is_connected():
                next_period = now + min(self.period_s, 0.5)  # again once connected
                continue
            self.client.publish(self.topic, json.dumps(message(report, self.fmt), default=str),
                                qos=1, retain=True)
            self._last, next_period = key, now + self.period_s
            self.published += 1


def check_topic(topic: str) -> None:
    if not topic or "#" in topic or "+" in topic or "\0" in topic:
        raise CandiagError(f"a health topic is a plain MQTT topic (no wildcard, not empty), "
                           f"got {topic!r}")
    if len(topic.encode()) > 65535:
        raise CandiagError("a health topic is at most 65535 bytes")
