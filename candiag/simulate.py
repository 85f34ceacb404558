"""What the observers would report if some components failed (pure).

Forward propagation of the same correct-behaviour model the kernel uses: a
connection fails when its producer or carrier is faulty or one of its inputs
fails; an observer of a failed connection (or of a faulty extra component)
is violated, the others ok. Component observers follow the failure mode:
``crash`` violates every observer of the component, ``hang`` only those that
a deadlock shows (progress; an observe-only liveness stays ok), ``silent``
none of them (only its outputs stop).

Used by the offline demo, by ``candiag diagnose --simulate`` and by the
benchmark's problem generator.
"""

from __future__ import annotations

import enum
from typing import Mapping

from .model.types import Model, ObserverType


class FailureMode(str, enum.Enum):
    CRASH = "crash"
    HANG = "hang"
    SILENT = "silent"


#: component observers that each failure mode violates
_VIOLATES = {
    FailureMode.CRASH: frozenset(ObserverType),
    FailureMode.HANG: frozenset({ObserverType.PROGRESS}),
    FailureMode.SILENT: frozenset(),
}


def failed_connections(model: Model, faulty: Mapping[str, FailureMode] | set[str]) -> set[str]:
    """Connections that stop working when ``faulty`` components fail."""
    bad_comps = set(faulty)
    failed: set[str] = set()
    consumers_of: dict[str, list[str]] = {}
    for conn in model.connections.values():
        for x in conn.inputs:
            consumers_of.setdefault(x, []).append(conn.id)
    stack = [c.id for c in model.connections.values()
             if c.producer in bad_comps or (c.via is not None and c.via in bad_comps)]
    while stack:
        cid = stack.pop()
        if cid in failed:
            continue
        failed.add(cid)
        stack.extend(consumers_of.get(cid, ()))
    return failed


def observations(model: Model, faulty: Mapping[str, FailureMode | str] | set[str],
                 observed: set[str] | None = None) -> dict[str, str]:
    """Observer states (``ok``/``violated``) for the given failures; only
    the observers in ``observed`` (default: all) report, others are absent."""
    modes = ({c: FailureMode(m) for c, m in faulty.items()} if isinstance(faulty, Mapping)
             else {c: FailureMode.CRASH for c in faulty})
    failed = failed_connections(model, modes)
    states: dict[str, str] = {}
    for oid, obs in model.observers.items():
        if observed is not None and oid not in observed:
            continue
        if obs.connection is not None:
            bad = obs.connection in failed or any(x in modes for x in obs.extra)
        else:
            mode = modes.get(obs.component or "")
            bad = mode is not None and obs.type in _VIOLATES[mode]
        states[oid] = "violated" if bad else "ok"
    return states
