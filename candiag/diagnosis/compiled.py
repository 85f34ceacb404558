"""A model compiled into integer-indexed arrays for the kernel.

Built once per model; every diagnosis then works on plain lists and ints.
"""

from __future__ import annotations

import math

from ..model.types import FaultMode, Model, ObserverType

#: Scores are integer log-odds (units of 1e-9) so sums are exact and ties
#: are ties.
SCORE_SCALE = 1_000_000_000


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
        self.strong_fault: list[bool] = [
            model.components[cid].fault_mode is FaultMode.ALL_OUTPUTS_FAIL
            for cid in self.comp_ids
        ]
        self.strong_fault_comps: list[int] = [c for c, s in enumerate(self.strong_fault) if s]
        self.score: list[int] = []
        for cid in self.comp_ids:
            p = model.components[cid].prior
            self.score.append(round(math.log(p / (1.0 - p)) * SCORE_SCALE))

        self.obs_ids: list[str] = list(model.observers)
        self.obs_index = {oid: i for i, oid in enumerate(self.obs_ids)}
        #: per observer: connection index or -1
        self.obs_conn: list[int] = []
        #: per observer: component index (component observers) or -1
        self.obs_comp: list[int] = []
        self.obs_extra: list[tuple[int, ...]] = []
        for oid in self.obs_ids:
            obs = model.observers[oid]
            self.obs_conn.append(conn_index[obs.connection] if obs.connection is not None else -1)
            self.obs_comp.append(comp_index[obs.component] if obs.component is not None else -1)
            self.obs_extra.append(tuple(comp_index[x] for x in obs.extra))
        #: per observer: components its violation also blames (Observer.suspects)
        self.obs_suspects: list[frozenset[int]] = [
            frozenset(comp_index[x] for x in model.observers[o].suspects) for o in self.obs_ids]
        self.has_suspects = any(self.obs_suspects)
        self.obs_types: list[ObserverType] = [model.observers[o].type for o in self.obs_ids]
