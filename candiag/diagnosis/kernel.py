"""The diagnosis kernel: model + observations in, ranked diagnoses out.

Pure and deterministic: the same model and observations give the same
result, in the same order, every time.
"""

from __future__ import annotations

import gc
from dataclasses import dataclass, field
from math import prod
from types import MappingProxyType
from typing import Callable, Iterable, Mapping, TypeVar

from ..errors import ObservationError
from ..model.types import Model, ObserverState
from . import conflicts as cf
from .compiled import SCORE_SCALE, CompiledModel
from .hitting import classes_of, min_card_part, parts_of, subset_minimal
from .ranking import ListStream, MergeStream, ProductStream, Stream


#: observer state (enum or its string) -> propagation code; unknown is 0
_CODES: dict[object, int] = {"ok": cf.OK, "violated": cf.VIOLATED, "unknown": cf.UNKNOWN}


_NONE: Mapping[str, str] = MappingProxyType({})

_A = TypeVar("_A")
_R = TypeVar("_R")


@dataclass(frozen=True)
class Diagnosis:
    """A set of abnormal components, with the log-odds of its prior and,
    per component, the mode it is abnormal in (its best mode that the
    observations leave)."""

    components: tuple[str, ...]
    log_odds: float
    modes: tuple[str, ...] = ()

    def mode_of(self, component: str) -> str:
        return self.modes[self.components.index(component)]

    def __len__(self) -> int:
        return len(self.components)


@dataclass(frozen=True)
class Conflict:
    """Components of which at least one is abnormal, and the observers that
    say so."""

    components: tuple[str, ...]
    observers: tuple[str, ...]


@dataclass(frozen=True)
class DiagnosisResult:
    """Minimal-cardinality diagnoses as groups: each group is a tuple of
    classes, each class a tuple of interchangeable components; a diagnosis
    takes one component of every class of one group. ``count`` is the exact
    number of diagnoses: 1 (the empty one) with no fault, 0 where some
    observations are explained by none and nothing else is in conflict."""

    cardinality: int
    count: int
    _groups: tuple[tuple[tuple[str, ...], ...], ...] | Callable[[], tuple]
    conflicts: tuple[Conflict, ...]
    unexplained: tuple[str, ...]
    exonerated: tuple[str, ...]
    best: Diagnosis | None = None
    _make_stream: Callable[[], Stream] | None = field(default=None, repr=False, compare=False)
    _streams: list[Stream] = field(default_factory=list, repr=False, compare=False)
    #: component -> its best mode (the compiled model's), and where the
    #: observations refuted that one, the mode they left
    _mode_names: Mapping[str, str] = field(default_factory=dict, repr=False, compare=False)
    mode_overrides: Mapping[str, str] = field(default_factory=dict)

    def mode_of(self, component: str) -> str:
        """The mode ``component`` is abnormal in, in these diagnoses."""
        return self.mode_overrides.get(component) or self._mode_names[component]

    def _named(self, components: tuple[str, ...], score: float) -> Diagnosis:
        names, overrides = self._mode_names, self.mode_overrides
        if overrides:
            return Diagnosis(components, score, tuple([overrides.get(c) or names[c] for c in components]))
        return Diagnosis(components, score, tuple([names[c] for c in components]))

    @property
    def groups(self) -> tuple[tuple[tuple[str, ...], ...], ...]:
        """The full set of minimal-cardinality diagnoses, as groups (at
        most 1000 groups; ``count`` is always exact)."""
        if callable(self._groups):
            object.__setattr__(self, "_groups", self._groups())  # computed once, on demand
        return self._groups  # type: ignore[return-value]

    @property
    def fault(self) -> bool:
        return bool(self.conflicts or self.unexplained)

    @property
    def inconsistent(self) -> bool:
        """Some observations are explained by no diagnosis."""
        return bool(self.unexplained)

    def diagnoses(self, limit: int | None = 100) -> list[Diagnosis]:
        """The ranked diagnoses (size, then prior, then name), at most
        ``limit`` of them (None: all ``count``)."""
        if self._make_stream is None:  # no conflict: the empty diagnosis, if it explains all
            return [Diagnosis((), 0.0)] if self.count else []
        if not self._streams:
            self._streams.append(self._make_stream())  # built on first use only
        stream = self._streams[0]
        out = []
        i = 0
        while limit is None or i < limit:
            item = stream.get(i)
            if item is None:
                break
            out.append(self._named(item[1], -item[0] / SCORE_SCALE))
            i += 1
        return out

    def first(self) -> Diagnosis:
        """The top-ranked diagnosis (computed with the result)."""
        if self.best is not None:
            return self.best
        found = self.diagnoses(1)
        return found[0] if found else Diagnosis((), 0.0)


class Kernel:
    """Diagnoses one model; compile once, diagnose often."""

    def __init__(self, model: Model) -> None:
        self.model = model
        self.compiled = _collector_paused(CompiledModel, model)

    # -- observations -------------------------------------------------------
    def _states(self, observations: Mapping[str, ObserverState | str]) -> dict[int, int]:
        index = self.compiled.obs_index
        codes = _CODES
        states: dict[int, int] = {}
        try:
            for oid, state in observations.items():
                code = codes[state]
                if code:
                    states[index[oid]] = code
        except (KeyError, TypeError):
            unknown = sorted(o for o in observations if o not in index)
            if unknown:
                raise ObservationError(
                    f"unknown observer {', '.join(unknown)}; known observers: "
                    f"{', '.join(sorted(index)) or 'none'}") from None
            bad = next(o for o, s in observations.items() if s not in codes)
            raise ObservationError(f"observer {bad}: expected ok, violated or unknown, "
                                   f"got {observations[bad]!r}") from None
        return states

    def observations(self, violated: Iterable[str] = (), ok: Iterable[str] = ()) -> dict[str, ObserverState]:
        obs = {o: ObserverState.OK for o in ok}
        obs.update({o: ObserverState.VIOLATED for o in violated})
        return obs

    # -- diagnosis ----------------------------------------------------------
    def diagnose(self, observations: Mapping[str, ObserverState | str]) -> DiagnosisResult:
        return _collector_paused(self._diagnose, observations)

    def _diagnose(self, observations: Mapping[str, ObserverState | str]) -> DiagnosisResult:
        cm = self.compiled
        prop = cf.propagate(cm, self._states(observations))
        ids, obs_ids = cm.comp_ids, cm.obs_ids
        named = [(len(k.comps), tuple(sorted([ids[c] for c in k.comps])), k.observers)
                 for k in prop.conflicts]
        named.sort()
        conflicts = tuple(Conflict(comps, (obs_ids[observers[0]],) if len(observers) == 1
                                   else tuple(sorted([obs_ids[o] for o in observers])))
                          for _, comps, observers in named)
        unexplained = tuple(sorted([obs_ids[o] for o in prop.unexplained])) if prop.unexplained else ()
        exonerated = tuple(sorted([ids[c] for c in prop.exonerated])) if prop.exonerated else ()
        score = cm.score
        modes, overrides = cm.mode_by_id, _NONE
        if prop.modes:  # some best modes refuted: the components rank by the modes left
            score = list(score)
            for c, (mode_score, _) in prop.modes.items():
                score[c] = mode_score
            overrides = {ids[c]: name for c, (_, name) in prop.modes.items()}
        if not prop.conflicts:  # no fault (one diagnosis: the empty one), or none explains
            return (DiagnosisResult(0, 0, (), (), unexplained, exonerated, None, None, [],
                                    modes, overrides) if unexplained
                    else DiagnosisResult(0, 1, ((),), (), unexplained, exonerated, None, None, [],
                                         modes, overrides))

        sets = [k.comps for k in prop.conflicts]
        common = frozenset.intersection(*sets) if len(sets) > 1 else sets[0]
        if common:
            # single faults: the components in every conflict, one class
            members = self._sorted_members(tuple(common), score)
            top = cm.comp_index[members[0]]
            best = Diagnosis((members[0],), score[top] / SCORE_SCALE,
                             (overrides.get(members[0]) or modes[members[0]],))
            return DiagnosisResult(1, len(common), ((members,),), conflicts, unexplained,
                                   exonerated, best,
                                   lambda: ListStream([(-score[c], (ids[c],)) for c in common]),
                                   [], modes, overrides)
        classes = classes_of(sets)
        class_conflicts = classes.conflicts
        per_part: list[list[tuple[int, ...]]] = []
        for part in parts_of(class_conflicts, len(classes.members)):
            per_part.append(min_card_part([class_conflicts[k] for k in part]))

        sizes = [len(m) for m in classes.members]
        cardinality = sum(len(sols[0]) for sols in per_part)
        count = prod(sum(prod(sizes[c] for c in sol) for sol in sols) for sols in per_part)
        used = sorted({c for sols in per_part for sol in sols for c in sol})
        members = {c: self._sorted_members(classes.members[c], score) for c in used}
        index = cm.comp_index
        best_names: list[str] = []
        best_score = 0
        for sols in per_part:  # the best of a product is the product of the bests
            choice = min(((-sum(score[index[members[c][0]]] for c in sol),
                           tuple(sorted(members[c][0] for c in sol))) for sol in sols))
            best_score -= choice[0]
            best_names.extend(choice[1])
        best_names.sort()
        best = Diagnosis(tuple(best_names), best_score / SCORE_SCALE,
                         tuple([overrides.get(c) or modes[c] for c in best_names]) if overrides
                         else tuple(map(modes.__getitem__, best_names)))
        all_members = classes.members

        def make_stream() -> Stream:
            class_streams = {c: ListStream([(-score[m], (ids[m],)) for m in all_members[c]])
                             for c in used}
            part_streams = [
                MergeStream([ProductStream([class_streams[c] for c in sol]) for sol in sols])
                for sols in per_part]
            return part_streams[0] if len(part_streams) == 1 else ProductStream(part_streams)

        return DiagnosisResult(cardinality, count, lambda: _group_list(per_part, members),
                               conflicts, unexplained, exonerated, best, make_stream, [], modes,
                               overrides)

    def _sorted_members(self, comps: tuple[int, ...], score: list[int]) -> tuple[str, ...]:
        ids = self.compiled.comp_ids
        return tuple(ids[c] for c in sorted(comps, key=lambda c: (-score[c], ids[c])))

    def subset_minimal(self, observations: Mapping[str, ObserverState | str],
                       max_size: int) -> list[tuple[str, ...]]:
        """All subset-minimal diagnoses with at most ``max_size``
        components, smallest first, then by name."""
        cm = self.compiled
        prop = cf.propagate(cm, self._states(observations))
        if not prop.conflicts:
            return [()]
        classes = classes_of([k.comps for k in prop.conflicts])
        found: set[tuple[str, ...]] = set()
        for sol in subset_minimal(classes.conflicts, max_size):
            combos: list[tuple[str, ...]] = [()]
            for cls in sol:
                combos = [c + (cm.comp_ids[m],) for c in combos for m in classes.members[cls]]
            found.update(tuple(sorted(c)) for c in combos)
        return sorted(found, key=lambda s: (len(s), s))


def _collector_paused(fn: Callable[[_A], _R], arg: _A) -> _R:
    """``fn(arg)`` with the cyclic garbage collector paused: the kernel
    (compiling a model, diagnosing) makes many small objects at once and no
    cycles, and a collection in the middle would cost more than the work
    (at 1,000 components it was a third of the compile), so it waits until
    after."""
    paused = gc.isenabled()
    gc.disable()
    try:
        return fn(arg)
    finally:
        if paused:
            gc.enable()


def _group_list(per_part: list[list[tuple[int, ...]]], members: Mapping[int, tuple[str, ...]],
                limit: int = 1000) -> tuple[tuple[tuple[str, ...], ...], ...]:
    """Groups as products of the parts' solutions (at most ``limit``)."""
    groups: list[tuple[tuple[str, ...], ...]] = [()]
    for sols in per_part:
        nxt = []
        for group in groups:
            for sol in sols:
                nxt.append(group + tuple(members[c] for c in sol))
                if len(nxt) >= limit:
                    break
            if len(nxt) >= limit:
                break
        groups = nxt
    return tuple(tuple(sorted(g)) for g in groups)


def diagnose(model: Model, observations: Mapping[str, ObserverState | str]) -> DiagnosisResult:
    """One-shot convenience: compile ``model`` and diagnose."""
    return Kernel(model).diagnose(observations)
