"""A model compiled into integer-indexed arrays for the kernel.

Built once per model; every diagnosis then works on plain lists and ints.
"""

from __future__ import annotations

import math

from ..model.types import Model, ObserverType

#: Scores are integer log-odds (units of 1e-9) so sums are exact and ties
#: are ties.
SCORE_SCALE = 1_000_000_000


def _score(p: float) -> int:
    return round(math.log(p / (1.0 - p)) * SCORE_SCALE)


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
        for j, cid in enumerate(self.conn_ids):
            conn = model.connections[cid]
            comps = [comp_index[conn.producer]]
            if conn.via is not None:
                comps.append(comp_index[conn.via])
            self.conn_comps.append(tuple(comps))
            self.conn_inputs.append(tuple(conn_index[x] for x in conn.inputs))
            for c in comps:
                self.direct_outputs[c].append(j)

        #: the cone of a connection whose inputs are all observed ok
        self.conn_cone0: list[frozenset[int]] = [frozenset(c) for c in self.conn_comps]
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
        #: component's score and mode in a diagnosis
        self.moded: list[tuple[int, tuple[tuple[int, str, bool, frozenset[int] | None], ...]]] = []
        seen_obs: dict[str, list[tuple[int, ObserverType]]] | None = None
        components = model.components
        for c, cid in enumerate(self.comp_ids):
            comp_modes = components[cid].fault_modes
            if len(comp_modes) == 1 and not comp_modes[0].seen_by:  # nothing to choose from
                mode = comp_modes[0]
                self.score.append(_score(mode.prior))
                self.mode_name.append(mode.name)
                self.strong_fault.append(mode.outputs_fail)
                continue
            if seen_obs is None:
                seen_obs = _own_observers(model)
            scored = sorted(((_score(m.prior), m) for m in comp_modes), key=lambda sm: -sm[0])
            self.score.append(scored[0][0])
            self.mode_name.append(scored[0][1].name)
            self.strong_fault.append(False)
            self.moded.append((c, tuple(
                (sc, m.name, m.outputs_fail,
                 frozenset([o for o, t in seen_obs.get(cid, ()) if t in m.seen_by]) if m.seen_by else None)
                for sc, m in scored)))
        self.strong_fault_comps: list[int] = [c for c, s in enumerate(self.strong_fault) if s]
        self.mode_by_id: dict[str, str] = dict(zip(self.comp_ids, self.mode_name))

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
        none: frozenset[int] = frozenset()
        for obs in model.observers.values():
            self.obs_conn.append(conn_index[obs.connection] if obs.connection is not None else -1)
            self.obs_comp.append(comp_index[obs.component] if obs.component is not None else -1)
            self.obs_extra.append(tuple([comp_index[x] for x in obs.extra]) if obs.extra else ())
            self.obs_suspects.append(frozenset([comp_index[x] for x in obs.suspects]) if obs.suspects
                                     else none)
            self.obs_types.append(obs.type)
        self.has_suspects = any(self.obs_suspects)


def _own_observers(model: Model) -> dict[str, list[tuple[int, ObserverType]]]:
    """Component id -> (index, type) of the observers of the component itself."""
    own: dict[str, list[tuple[int, ObserverType]]] = {}
    for i, obs in enumerate(model.observers.values()):
        if obs.connection is None and obs.component is not None:
            own.setdefault(obs.component, []).append((i, obs.type))
    return own
