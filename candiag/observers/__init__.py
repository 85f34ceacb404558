"""Observers' logic (pure): state machines fed with events and the time."""

from __future__ import annotations

from typing import Callable

from ..model.types import Model, Observer, ObserverType
from .base import Notice, ObserverLogic, Transition
from .busstate import BusState, ErrorFrame, decode_error_frame
from .cadence import ForeignFrames
from .canopen import Emcy, Heartbeat, NodeGuard, decode_emcy
from .process import Alive, Memory, ProcessSample, Progress, Threads
from .signals import MessageCounter, SignalChange, SignalRange
from .timing import Calls, Conditional, Periodic

__all__ = [
    "Alive", "BusState", "ForeignFrames", "Calls", "Conditional", "Emcy", "ErrorFrame", "Heartbeat", "Memory",
    "MessageCounter", "NodeGuard", "Notice", "ObserverLogic", "Periodic", "ProcessSample", "Progress",
    "SignalChange", "SignalRange", "Threads", "Transition",
    "build_observer", "build_observers", "decode_emcy", "decode_error_frame",
]


_LOGIC: dict[ObserverType, Callable[[Observer], ObserverLogic]] = {
    ObserverType.PERIODIC_EVENT: lambda spec: Periodic(spec, "event"),
    ObserverType.PERIODIC_FRAME: lambda spec: Periodic(spec, "frame"),
    ObserverType.CONDITIONAL_EVENT: lambda spec: Conditional(spec, "event"),
    ObserverType.CONDITIONAL_FRAME: lambda spec: Conditional(spec, "frame"),
    ObserverType.PERIODIC_CALL: Calls,
    ObserverType.HEARTBEAT: Heartbeat,
    ObserverType.EMCY: Emcy,
    ObserverType.BUS_STATE: BusState,
    ObserverType.ALIVE: Alive,
    ObserverType.THREADS: Threads,
    ObserverType.PROGRESS: Progress,
    ObserverType.MEMORY: Memory,
    ObserverType.SIGNAL_RANGE: SignalRange,
    ObserverType.SIGNAL_CHANGE: SignalChange,
    ObserverType.MESSAGE_COUNTER: MessageCounter,
    ObserverType.NODE_GUARD: NodeGuard,
    ObserverType.FOREIGN_FRAMES: ForeignFrames,
}


def build_observer(spec: Observer) -> ObserverLogic:
    return _LOGIC[spec.type](spec)


def build_observers(model: Model) -> dict[str, ObserverLogic]:
    return {oid: build_observer(spec) for oid, spec in model.observers.items()}
