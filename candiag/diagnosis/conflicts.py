"""Conflicts by propagation over the dependency graph.

For a connection y produced by c the model says

    ¬AB(c) ∧ ¬AB(via) ∧ ⋀ ok(x) for x in I(y)  →  ok(y)

so ok(y) is predicted exactly when no component in the *cone* of y is
abnormal, where the cone collects producer and carrier of y and, through
every input x not observed ok, the cone of x (an observed ok(x) is a fact and
cuts the cone). A violated observation of y is therefore the conflict
cone(y); if the cone reaches another connection observed violated, the
conflict contains that one's and is not minimal, so it is dropped. Over a
feedback loop the cone is read as the greatest fixpoint: a loop whose members
are all normal is expected to work.

Fault modes exonerate: a component with ``all_outputs_fail`` whose direct
output is observed ok is not abnormal, so it leaves every conflict; a
conflict left empty is an observation no diagnosis can explain.
"""

from __future__ import annotations

from dataclasses import dataclass

from .compiled import CompiledModel

UNKNOWN, OK, VIOLATED = 0, 1, 2


@dataclass
class ConflictSet:
    """Working conflict: component indices and the observers behind it."""

    comps: frozenset[int]
    observers: list[int]


@dataclass
class Propagation:
    conflicts: list[ConflictSet]
    unexplained: list[int]  # observer indices
    exonerated: list[int]  # component indices


def _cone(cm: CompiledModel, start: int, status: list[int], extra: tuple[int, ...]) -> frozenset[int] | None:
    """Components in the cone of connection ``start``; None if the cone
    reaches a connection observed violated (the conflict is not minimal)."""
    comps: set[int] = set(extra)
    comps.update(cm.conn_comps[start])
    seen = {start}
    stack = [start]
    inputs = cm.conn_inputs
    conn_comps = cm.conn_comps
    while stack:
        j = stack.pop()
        for x in inputs[j]:
            st = status[x]
            if st == OK or x in seen:
                continue
            if st == VIOLATED:
                return None
            seen.add(x)
            comps.update(conn_comps[x])
            stack.append(x)
    return frozenset(comps)


def propagate(cm: CompiledModel, states: dict[int, int]) -> Propagation:
    """``states``: observer index -> OK or VIOLATED (unknown ones absent)."""
    n_conn = len(cm.conn_ids)
    status = [UNKNOWN] * n_conn
    plain_violated: dict[int, list[int]] = {}  # conn -> violated observers w/o extras
    extra_violated: list[int] = []
    comp_violated: dict[int, list[int]] = {}
    obs_conn, obs_comp, obs_extra = cm.obs_conn, cm.obs_comp, cm.obs_extra
    for o, st in states.items():
        j = obs_conn[o]
        if j < 0:
            if st == VIOLATED:
                c = obs_comp[o]
                if c in comp_violated:
                    comp_violated[c].append(o)
                else:
                    comp_violated[c] = [o]
        elif st == OK:
            status[j] = OK
        elif obs_extra[o]:
            extra_violated.append(o)
        elif j in plain_violated:
            plain_violated[j].append(o)
        else:
            plain_violated[j] = [o]

    unexplained: list[int] = []
    for j, observers in plain_violated.items():
        if status[j] == OK:
            # one observer says ok(y), another not ok(y): no diagnosis helps
            unexplained.extend(observers)
        else:
            status[j] = VIOLATED

    exonerated: set[int] = set()
    for c in cm.strong_fault_comps:
        for j in cm.direct_outputs[c]:
            if status[j] == OK:
                exonerated.add(c)
                break

    raw: list[ConflictSet] = []
    for c, observers in comp_violated.items():
        raw.append(ConflictSet(frozenset((c,)), list(observers)))
    for j, observers in plain_violated.items():
        if status[j] != VIOLATED:
            continue
        cone = _cone(cm, j, status, ())
        if cone is not None:
            raw.append(ConflictSet(cone, list(observers)))
    for o in extra_violated:
        j = cm.obs_conn[o]
        if status[j] == VIOLATED:
            continue  # superset of that connection's own conflict
        if status[j] == OK:
            cone: frozenset[int] | None = frozenset(cm.obs_extra[o])
        else:
            cone = _cone(cm, j, status, cm.obs_extra[o])
        if cone is not None:
            raw.append(ConflictSet(cone, [o]))

    if exonerated:
        pruned = []
        for conflict in raw:
            comps = conflict.comps - exonerated
            if comps:
                pruned.append(ConflictSet(comps, conflict.observers))
            else:
                unexplained.extend(conflict.observers)
        raw = pruned
    return Propagation(_minimal(raw), sorted(set(unexplained)), sorted(exonerated))


def _minimal(conflicts: list[ConflictSet]) -> list[ConflictSet]:
    """Merge equal conflicts and drop supersets (they add nothing)."""
    by_set: dict[frozenset[int], ConflictSet] = {}
    for conflict in conflicts:
        known = by_set.get(conflict.comps)
        if known is None:
            by_set[conflict.comps] = ConflictSet(conflict.comps, list(conflict.observers))
        else:
            known.observers.extend(conflict.observers)
    ordered = sorted(by_set.values(), key=lambda c: len(c.comps))
    kept: list[ConflictSet] = []
    # index kept conflicts by element: a superset must contain every element
    # of a kept subset, so only conflicts sharing its rarest element are tested
    by_elem: dict[int, list[int]] = {}
    for conflict in ordered:
        comps = conflict.comps
        candidates: set[int] = set()
        for c in comps:
            candidates.update(by_elem.get(c, ()))
        if any(kept[k].comps <= comps for k in candidates):
            continue
        index = len(kept)
        kept.append(conflict)
        for c in comps:
            by_elem.setdefault(c, []).append(index)
    return kept
