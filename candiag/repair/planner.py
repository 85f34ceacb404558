"""The repair planner (pure): model + diagnosis in, an ordered plan out.

The paper, section 3.3: put the diagnosis into R; add every component that
strongly depends on a member of R until nothing is added. Stop first those
members of R on which no member of R still running strongly depends, and so
on; then start in the reverse order.

Placement of what is not a service (DESIGN.md): a CANopen node is
reinitialised in its place in the start order (NMT reset, boot-up, SDO
configuration, NMT start); a bus is taken down in its place in the stop
order and reopened in its place in the start order. Carriers are ordered
like servers: a bus or broker in R is stopped after and started before every
member of R that sends over it, and a node's bus before the node.

A component diagnosed in a mode that a restart does not fix (a degraded
bus: its wiring, not its software) is reported, not put into R.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Iterable, Mapping

from ..model.types import Kind, Model


class Action(str, enum.Enum):
    STOP = "stop"
    START = "start"
    REINIT = "reinit"  # CANopen node: reset, boot-up, SDO, start


@dataclass(frozen=True)
class Step:
    action: Action
    component: str
    kind: Kind


@dataclass(frozen=True)
class RepairPlan:
    """``restart`` is R (sorted); ``stop`` and ``start`` the components in
    the order they are stopped and started (a node appears only in
    ``start``: its reinitialisation is one step); ``stages`` are the stop
    levels of the paper (all of a level can be stopped together);
    ``cannot_restart`` are members of R that candiag must not or cannot
    restart (observe-only services, plain CAN devices); ``report`` are
    members of the diagnosis whose mode a restart does not fix (reported,
    not restarted); ``modes`` the mode of each member of the diagnosis
    where it was given."""

    diagnosis: tuple[str, ...]
    restart: tuple[str, ...]
    stop: tuple[str, ...]
    start: tuple[str, ...]
    stages: tuple[tuple[str, ...], ...]
    steps: tuple[Step, ...]
    cannot_restart: tuple[str, ...]
    report: tuple[str, ...] = ()
    modes: Mapping[str, str] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return not self.cannot_restart and not self.report

    def describe(self) -> str:
        reported = "; ".join(f"report {c} ({self.modes[c]}: not fixed by a restart)"
                             for c in self.report)
        if not self.restart:
            return reported or "nothing to repair"
        text = "; ".join(f"{s.action.value} {s.component}" for s in self.steps)
        if self.cannot_restart:
            text += f"; cannot restart {', '.join(self.cannot_restart)} (observe only)"
        return text + (f"; {reported}" if reported else "")

    def to_json(self) -> dict:
        return {
            "diagnosis": list(self.diagnosis),
            "restart": list(self.restart),
            "stop": list(self.stop),
            "start": list(self.start),
            "stages": [list(s) for s in self.stages],
            "steps": [{"action": s.action.value, "component": s.component, "kind": s.kind.value}
                      for s in self.steps],
            "cannot_restart": list(self.cannot_restart),
            "complete": self.complete,
            "report": list(self.report),
            "modes": dict(self.modes),
        }


def restart_set(model: Model, diagnosis: Iterable[str]) -> set[str]:
    """R: the diagnosis closed over strong dependents."""
    dependents: dict[str, set[str]] = {}
    for conn in model.connections.values():
        if conn.strong:
            dependents.setdefault(conn.producer, set()).update(conn.consumers)
    members = set(diagnosis)
    stack = list(members)
    while stack:
        for dep in dependents.get(stack.pop(), ()):
            if dep not in members:
                members.add(dep)
                stack.append(dep)
    return members


def _order_edges(model: Model, members: set[str]) -> dict[str, set[str]]:
    """``after[x]`` = members that must be stopped after x (x depends on them)."""
    after: dict[str, set[str]] = {m: set() for m in members}
    for conn in model.connections.values():
        if conn.strong and conn.producer in members:
            for consumer in conn.consumers:
                if consumer in members and consumer != conn.producer:
                    after[consumer].add(conn.producer)
        if conn.via in members:
            for user in (conn.producer, *conn.consumers):
                if user in members and user != conn.via:
                    after[user].add(conn.via)
    for m in members:
        comp = model.components[m]
        bus = comp.params.get("bus") if comp.kind in (Kind.CANOPEN_NODE, Kind.CAN_NODE) else None
        if bus in members:
            after[m].add(bus)
    return after


def _stages(members: set[str], after: dict[str, set[str]]) -> list[list[str]]:
    """Stop levels: first the members nothing in R still depends on."""
    dependents: dict[str, set[str]] = {m: set() for m in members}
    for x, deps in after.items():
        for d in deps:
            dependents[d].add(x)
    remaining = set(members)
    stages = []
    while remaining:
        level = sorted(m for m in remaining if not (dependents[m] & remaining))
        if not level:  # a cycle through carriers only; strong cycles are rejected by the loader
            level = sorted(remaining)
        stages.append(level)
        remaining.difference_update(level)
    return stages


def plan_repair(model: Model, diagnosis: Iterable[str],
                modes: Mapping[str, str] | None = None) -> RepairPlan:
    """``modes``: the mode of each member of the diagnosis (a
    :class:`~candiag.diagnosis.Diagnosis`'s); a member without one is in
    its component's best mode."""
    diagnosis = tuple(sorted(set(diagnosis)))
    named = {c: (modes or {}).get(c) or model.components[c].best_mode.name for c in diagnosis}
    report = tuple(c for c in diagnosis if not _restart_fixes(model, c, named[c]))
    members = restart_set(model, [c for c in diagnosis if c not in report])
    stages = _stages(members, _order_edges(model, members))
    order = [m for level in stages for m in level]
    cannot = sorted(m for m in members if not _repairable(model, m))
    stop_steps: list[Step] = []
    start_steps: list[Step] = []
    for m in order:
        kind = model.components[m].kind
        if m in cannot or kind is Kind.CANOPEN_NODE:
            continue
        stop_steps.append(Step(Action.STOP, m, kind))
    for m in reversed(order):
        kind = model.components[m].kind
        if m in cannot:
            continue
        action = Action.REINIT if kind is Kind.CANOPEN_NODE else Action.START
        start_steps.append(Step(action, m, kind))
    return RepairPlan(
        diagnosis=diagnosis,
        restart=tuple(sorted(members)),
        stop=tuple(s.component for s in stop_steps),
        start=tuple(s.component for s in start_steps),
        stages=tuple(tuple(level) for level in stages),
        steps=tuple(stop_steps + start_steps),
        cannot_restart=tuple(cannot),
        report=report,
        modes=named,
    )


def _restart_fixes(model: Model, component: str, mode: str) -> bool:
    return model.components[component].mode(mode).restart


def _repairable(model: Model, component: str) -> bool:
    comp = model.components[component]
    if comp.kind is Kind.CAN_NODE:
        return False
    if comp.kind in (Kind.SERVICE, Kind.BROKER):
        return comp.restartable
    return True
