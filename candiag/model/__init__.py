"""The system model (DESIGN.md): components, connections, observers."""

from .loader import load_model, parse_model
from .types import (
    Backend, Component, Connection, ConnectionType, FaultMode, Kind, Model, NMTState,
    Observer, ObserverState, ObserverType, RateLimit, RepairSettings, SdoWrite,
)

__all__ = [
    "Backend", "Component", "Connection", "ConnectionType", "FaultMode", "Kind", "Model",
    "NMTState", "Observer", "ObserverState", "ObserverType", "RateLimit", "RepairSettings", "SdoWrite",
    "load_model", "parse_model",
]
