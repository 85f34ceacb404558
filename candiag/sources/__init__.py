"""Sources: the outside world turned into timestamped events.

The software's event channel (the paper's CORBA event channel and
interceptors) is watched by a tap behind the middleware-neutral interface
of :mod:`.channel`; one module per middleware::

    channel   ChannelTap and ChannelSink (Protocols), the call convention
    mqtt      MqttTap: a passive MQTT 3.1.1 subscriber of its own (mqttwire)
              on a plain socket (docs/event-channel.md)
    broker    a mosquitto (or embedded amqtt) broker for tests and the demo

Taps are loaded lazily from :data:`TAPS` (name -> (module, class)), so that
importing this package needs no middleware library.
"""

from __future__ import annotations

import importlib

from ..errors import AdapterError
from .channel import ChannelSink, ChannelTap, CorrId, call_pair, correlation_id, watched_topics

__all__ = ["TAPS", "ChannelSink", "ChannelTap", "CorrId", "call_pair", "correlation_id",
           "tap_class", "watched_topics"]

#: Middleware name -> (module, class) of its tap.
TAPS: dict[str, tuple[str, str]] = {
    "mqtt": ("candiag.sources.mqtt", "MqttTap"),
}


def tap_class(middleware: str) -> type:
    """The tap class for ``middleware`` (a key of :data:`TAPS`)."""
    try:
        module_name, class_name = TAPS[middleware]
    except KeyError:
        known = ", ".join(sorted(TAPS))
        raise AdapterError(f"unknown middleware: {middleware!r} (known: {known})") from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise AdapterError(f"cannot load the {middleware} tap: {exc}") from exc
    return getattr(module, class_name)
