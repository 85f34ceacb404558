"""Observers' logic (pure): state machines fed with events and the time."""

from __future__ import annotations

from ..model.types import Model, Observer, ObserverType
from .base import Notice, ObserverLogic, Transition
from .busstate import BusState, ErrorFrame, decode_error_frame
from .canopen import Emcy, Heartbeat, decode_emcy
from .process import Alive, Memory, ProcessSample, Progress, Threads
from .timing import Calls, Conditional, Periodic

__all__ = [
    "Alive", "BusState", "Calls", "Conditional", "Emcy", "ErrorFrame", "Heartbeat", "Memory",
    "Notice", "ObserverLogic", "Periodic", "ProcessSample", "Progress", "Threads", "Transition",
    "build_observer", "build_observers", "decode_emcy", "decode_error_frame",
]


def build_observer(spec: Observer) -> ObserverLogic:
    t = spec.type
    if t is ObserverType.PERIODIC_EVENT:
        return Periodic(spec, "event")
    if t is ObserverType.PERIODIC_FRAME:
        return Periodic(spec, "frame")
    if t is ObserverType.CONDITIONAL_EVENT:
        return Conditional(spec, "event")
    if t is ObserverType.CONDITIONAL_FRAME:
        return Conditional(spec, "frame")
    if t is ObserverType.PERIODIC_CALL:
        return Calls(spec)
    if t is ObserverType.HEARTBEAT:
        return Heartbeat(spec)
    if t is ObserverType.EMCY:
        return Emcy(spec)
    if t is ObserverType.BUS_STATE:
        return BusState(spec)
    if t is ObserverType.ALIVE:
        return Alive(spec)
    if t is ObserverType.THREADS:
        return Threads(spec)
    if t is ObserverType.PROGRESS:
        return Progress(spec)
    if t is ObserverType.MEMORY:
        return Memory(spec)
    raise ValueError(f"no logic for observer type {t}")  # pragma: no cover


def build_observers(model: Model) -> dict[str, ObserverLogic]:
    return {oid: build_observer(spec) for oid, spec in model.observers.items()}
