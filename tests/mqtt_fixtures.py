"""pytest fixtures: real MQTT brokers on 127.0.0.1 (no mocks).

Import the fixtures a test module needs::

    from .mqtt_fixtures import mosquitto, mosquitto_restartable  # noqa: F401

- ``mosquitto`` (session): one mosquitto for the session; yields a
  :class:`BrokerAddress` (host, port) only, so no test can stop it.
- ``mosquitto_restartable`` (function): a mosquitto of the test's own, as the
  :class:`~candiag.sources.broker.MosquittoBroker` itself (``stop()``,
  ``kill()``, ``start()`` on the same port).
- ``amqtt_broker`` (function): the embedded Python fallback, likewise.

Each skips with the reason when its broker is not installed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import pytest

from candiag.sources.broker import AmqttBroker, MosquittoBroker, amqtt_available, find_mosquitto

NO_MOSQUITTO = "no mosquitto binary on PATH or in /usr/sbin: apt-get install mosquitto"
NO_AMQTT = "amqtt is not installed in this interpreter: pip install amqtt"


@dataclass(frozen=True)
class BrokerAddress:
    name: str
    host: str
    port: int


def _need_mosquitto() -> None:
    if find_mosquitto() is None:
        pytest.skip(NO_MOSQUITTO)


@pytest.fixture(scope="session")
def mosquitto(tmp_path_factory: pytest.TempPathFactory) -> Iterator[BrokerAddress]:
    _need_mosquitto()
    broker = MosquittoBroker(workdir=tmp_path_factory.mktemp("mosquitto"))
    broker.start()
    try:
        yield BrokerAddress(broker.name, broker.host, broker.port)
    finally:
        broker.close()


@pytest.fixture
def mosquitto_restartable(tmp_path: object) -> Iterator[MosquittoBroker]:
    _need_mosquitto()
    broker = MosquittoBroker(workdir=tmp_path)  # type: ignore[arg-type]
    broker.start()
    try:
        yield broker
    finally:
        broker.close()


@pytest.fixture
def amqtt_broker(tmp_path: object) -> Iterator[AmqttBroker]:
    if not amqtt_available():
        pytest.skip(NO_AMQTT)
    broker = AmqttBroker(workdir=tmp_path)  # type: ignore[arg-type]
    broker.start()
    try:
        yield broker
    finally:
        broker.close()
