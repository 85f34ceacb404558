"""A model compiled into integer-indexed arrays for the kernel.

Built once per model; every diagnosis then works on plain lists and ints.
"""

from __future__ import annotations

import math
from operator import itemgetter

from ..model.types import Mode, Model, ObserverType

#: Scores are integer log-odds (units of 1e-9) so sums are exact and ties
#: are ties.
SCORE_SCALE = 1_000_000_000


def _score(p: float) -> int:
    return round(math.log(p / (1.0 - p)) * SCORE_SCALE)


_first = itemgetter(0)


class CompiledModel:
    """Index structure of a :class:`~candiag.model.Model` for the kernel."""

    def __init__(self, model: Model) -> None:
        self.model = model
        self.comp_ids: list[str] = list(model.components)
        comp_index = {cid: i for i, cid in enumerate(self.comp_ids)}
        self.comp_index = comp_index
        self.conn_ids: list[str] = list(model.connections)
        conn_index = {cid: i for i, cid in enumerate(self.conn_ids)}
        self.conn_index = conn_index
        n_comp = len(self.comp_ids)

        #: components whose ¬AB is in the connection's clause (producer, via)
        self.conn_comps: list[tuple[int, ...]] = []
        #: I(y) as connection indices
        self.conn_inputs: list[tuple[int, ...]] = []
        self.direct_outputs: list[list[int]] = [[] for _ in range(n_comp)]
        add_comps, add_inputs, outputs = self.conn_comps.append, self.conn_inputs.append, self.direct_outputs
        for j, conn in enumerate(model.connections.values()):
            p = comp_index[conn.producer]
            outputs[p].append(j)
            if conn.via is None:
                add_comps((p,))
            else:
                v = comp_index[conn.via]
                outputs[v].append(j)
                add_comps((p, v))
            add_inputs(tuple([conn_index[x] for x in conn.inputs]) if conn.inputs else ())

        #: the cone of a connection whose inputs are all observed ok
        self.conn_cone0: list[frozenset[int]] = [frozenset(c) for c in self.conn_comps]

        self.obs_ids: list[str] = list(model.observers)
        self.obs_index = {oid: i for i, oid in enumerate(self.obs_ids)}
        #: per observer: connection index or -1
        self.obs_conn: list[int] = []
        #: per observer: component index (component observers) or -1
        self.obs_comp: list[int] = []
        self.obs_extra: list[tuple[int, ...]] = []
        #: per observer: components its violation also blames (Observer.suspects)
        self.obs_suspects: list[frozenset[int]] = []
        self.obs_types: list[ObserverType] = []
        add_conn, add_comp, add_extra = self.obs_conn.append, self.obs_comp.append, self.obs_extra.append
        add_suspects, add_type = self.obs_suspects.append, self.obs_types.append
        none: frozenset[int] = frozenset()
        #: component -> its own observers (a component observer, no connection)
        own: dict[int, list[int]] = {}
        for o, obs in enumerate(model.observers.values()):
            if obs.connection is not None:
                add_conn(conn_index[obs.connection])
                add_comp(comp_index[obs.component] if obs.component is not None else -1)
            elif obs.component is not None:
                c = comp_index[obs.component]
                add_conn(-1)
                add_comp(c)
                if c in own:
                    own[c].append(o)
                else:
                    own[c] = [o]
            else:
                add_conn(-1)
                add_comp(-1)
            add_extra(tuple([comp_index[x] for x in obs.extra]) if obs.extra else ())
            add_suspects(frozenset([comp_index[x] for x in obs.suspects]) if obs.suspects else none)
            add_type(obs.type)
        self.has_suspects = any(self.obs_suspects)

        #: components whose one mode fails every output (one ok output exonerates)
        self.strong_fault: list[bool] = []
        #: per component: its best mode's score and name (the ranking where
        #: no observation refutes a mode)
        self.score: list[int] = []
        self.mode_name: list[str] = []
        #: components with several modes or one seen by an observer: per
        #: mode (score, name, outputs_fail, the observers it shows on or
        #: None where it is not seen by any),
        #: best first; which of them the observations leave decides the
        #: component's score and mode in a diagnosis. Third, where every
        #: mode fails every output or is seen by observers (a bus: dead,
        #: degraded), the mode left while none of its own observers is
        #: violated and no output is ok, as a rank into the modes (-1: none
        #: left), else None
        self.moded: list[tuple[int, tuple[tuple[int, str, bool, frozenset[int] | None], ...],
                               int | None]] = []
        add_strong, add_score, add_name = self.strong_fault.append, self.score.append, self.mode_name.append
        log = math.log
        for c, comp in enumerate(model.components.values()):
            comp_modes = comp.modes or comp.fault_modes
            if len(comp_modes) == 1 and not comp_modes[0].seen_by:  # nothing to choose from
                mode = comp_modes[0]
                p = mode.prior
                add_score(round(log(p / (1.0 - p)) * SCORE_SCALE))  # _score(p), without the call
                add_name(mode.name)
                add_strong(mode.outputs_fail)
                continue
            scored = sorted([(_score(m.prior), m) for m in comp_modes], key=_first,
                            reverse=True)  # stable: equals keep the model's order
            add_score(scored[0][0])
            add_name(scored[0][1].name)
            add_strong(False)
            types = self.obs_types
            self.moded.append((c, tuple([
                (sc, m.name, m.outputs_fail,
                 frozenset([o for o in own.get(c, ()) if types[o] in m.seen_by]) if m.seen_by else None)
                for sc, m in scored]), _quiet([m for _, m in scored])))
        self.strong_fault_comps: list[int] = [c for c, s in enumerate(self.strong_fault) if s]
        self.mode_by_id: dict[str, str] = dict(zip(self.comp_ids, self.mode_name))


def _quiet(modes: list[Mode]) -> int | None:
    """Where every mode fails every output or is seen by observers: the
    rank of the first that neither an ok output nor its observers refute
    while no output is ok and no own observer violated (-1: none); else
    None (a weak mode, which nothing refutes)."""
    quiet = -1
    for rank, m in enumerate(modes):
        if not m.outputs_fail and not m.seen_by:
            return None
        if m.outputs_fail and not m.seen_by and quiet < 0:
            quiet = rank
    return quiet
