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

Several observers of one connection watch different aspects of it (a
response time, a rate, a DLC): the connection is not ok if any of them is
violated, and ok only if none is violated and one is satisfied.

Fault modes exonerate: a component with ``all_outputs_fail`` whose direct
output is observed ok is not abnormal, so it leaves every conflict; a
conflict left empty is an observation no diagnosis can explain. A component
with several modes (GDE+) leaves only when the observations refute every
one: a mode that fails every output is refuted by an ok output, a mode seen
by the component's own observers is a candidate only while one of them is
violated (a degraded bus, on its bus-state observer). The best mode left
gives the component's score and its name in the diagnosis.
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
    #: component index -> (score, mode name), where the observations
    #: refuted its best mode but not all
    modes: dict[int, tuple[int, str]] | None = None


def _cone(cm: CompiledModel, start: int, status: list[int], extra: tuple[int, ...]) -> frozenset[int] | None:
    """Components in the cone of connection ``start``; None if the cone
    reaches a connection observed violated (the conflict is not minimal)."""
    inputs = cm.conn_inputs
    slow = False
    for x in inputs[start]:
        st = status[x]
        if st == VIOLATED:
            return None
        if st != OK:
            slow = True
    if not slow:  # every input observed ok (or none): the cone is the clause itself
        return frozenset(cm.conn_comps[start] + extra) if extra else cm.conn_cone0[start]
    comps: set[int] = set(extra)
    comps.update(cm.conn_comps[start])
    seen = {start}
    stack = [start]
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
    status = [UNKNOWN] * len(cm.conn_ids)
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
    for j in plain_violated:
        # a violation wins over a satisfied observer of another aspect of
        # the same connection (a babbler keeps a conditional observer happy)
        status[j] = VIOLATED

    exonerated: set[int] = set()
    direct_outputs = cm.direct_outputs
    for c in cm.strong_fault_comps:
        for j in direct_outputs[c]:
            if status[j] == OK:
                exonerated.add(c)
                break

    modes: dict[int, tuple[int, str]] | None = None
    for c, comp_modes, quiet in cm.moded:
        if quiet is not None and c not in comp_violated:
            # none of its own observers is violated, which refutes its modes
            # seen by observers; an ok output refutes those that fail every
            # output: where there is one, all are refuted
            for j in direct_outputs[c]:
                if status[j] == OK:
                    exonerated.add(c)
                    break
            else:
                if quiet < 0:
                    exonerated.add(c)
                elif quiet:
                    if modes is None:
                        modes = {}
                    modes[c] = comp_modes[quiet][:2]
            continue
        own = comp_violated.get(c)  # its own observers that are violated
        ok_output = -1  # an output observed ok: 1, none: 0, not looked for yet: -1
        rank = 0
        for score, name, outputs_fail, seen in comp_modes:
            if outputs_fail:  # an ok output refutes it
                if ok_output < 0:
                    ok_output = 0
                    for j in direct_outputs[c]:
                        if status[j] == OK:
                            ok_output = 1
                            break
                if ok_output:
                    rank += 1
                    continue
            if seen is not None and (own is None or seen.isdisjoint(own)):
                rank += 1  # it shows there, and none is violated
                continue
            if rank:
                if modes is None:
                    modes = {}
                modes[c] = (score, name)
            break
        else:
            exonerated.add(c)

    # raw conflicts as (components, observers) pairs, equal ones merged
    raw: dict[frozenset[int], list[int]] = {}
    for c, observers in comp_violated.items():
        raw[frozenset((c,))] = list(observers)
    cone_of = _cone
    suspects = cm.obs_suspects if cm.has_suspects else None
    for j, observers in plain_violated.items():
        if status[j] != VIOLATED:
            continue
        cone = cone_of(cm, j, status, ())
        if cone is None:
            continue
        if suspects is not None and any(suspects[o] for o in observers):
            for o in observers:  # each its own cone: the connection's and its suspects
                raw.setdefault(cone | suspects[o], []).append(o)
            continue
        known = raw.get(cone)
        if known is None:
            raw[cone] = list(observers)
        else:
            known.extend(observers)
    for o in extra_violated:
        j = obs_conn[o]
        st = status[j]
        if st == VIOLATED:
            continue  # superset of that connection's own conflict
        cone = frozenset(obs_extra[o]) if st == OK else cone_of(cm, j, status, obs_extra[o])
        if cone is not None:
            known = raw.get(cone)
            if known is None:
                raw[cone] = [o]
            else:
                known.append(o)

    if exonerated:
        pruned: dict[frozenset[int], list[int]] = {}
        for comps, observers in raw.items():
            rest = comps - exonerated
            if not rest:
                unexplained.extend(observers)
            elif rest in pruned:
                pruned[rest].extend(observers)
            else:
                pruned[rest] = observers
        raw = pruned
    return Propagation(_minimal(raw), sorted(set(unexplained)), sorted(exonerated), modes)


def _minimal(raw: dict[frozenset[int], list[int]]) -> list[ConflictSet]:
    """Drop conflicts that are supersets of others (they add nothing)."""
    if len(raw) <= 1:
        return [ConflictSet(comps, observers) for comps, observers in raw.items()]
    frequency: dict[int, int] = {}
    get = frequency.get
    for comps in raw:
        for c in comps:
            frequency[c] = get(c, 0) + 1
    kept: list[ConflictSet] = []
    # a kept subset K of C has its rarest element in C: index each kept
    # conflict under its rarest element only, and look up C's elements
    by_rarest: dict[int, list[frozenset[int]]] = {}
    lookup = by_rarest.get
    freq = frequency.__getitem__
    for comps in sorted(raw, key=len):
        superset = False
        for c in comps:
            candidates = lookup(c)
            if candidates is not None:
                for other in candidates:
                    if other <= comps:
                        superset = True
                        break
                if superset:
                    break
        if superset:
            continue
        rarest = min(comps, key=freq) if len(comps) > 1 else next(iter(comps))
        if rarest in by_rarest:
            by_rarest[rarest].append(comps)
        else:
            by_rarest[rarest] = [comps]
        kept.append(ConflictSet(comps, raw[comps]))
    return kept
