"""Minimal hitting sets of conflicts, exploiting the structure.

- Components that lie in exactly the same conflicts are interchangeable: they
  form one *class*, and the search runs over classes (a chain of services
  with one observer at its end is one class, however long).
- Conflicts that share no class are independent *parts*; a minimal-cardinality
  diagnosis is one per part, and the count is a product.
- A part whose conflicts have a class in common has single-fault diagnoses:
  the intersection. Otherwise an exact branch-and-bound search with a
  disjoint-conflict lower bound enumerates every minimal-cardinality hitting
  set once (branching on the smallest unhit conflict, excluding the classes
  of earlier branches).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator


@dataclass(frozen=True)
class Classes:
    members: list[tuple[int, ...]]  # class -> component indices
    conflicts: list[frozenset[int]]  # conflict -> class indices


def classes_of(conflicts: list[frozenset[int]]) -> Classes:
    signature: dict[int, list[int]] = {}
    for k, conflict in enumerate(conflicts):
        for c in conflict:
            signature.setdefault(c, []).append(k)
    by_sig: dict[tuple[int, ...], list[int]] = {}
    for c, sig in signature.items():
        by_sig.setdefault(tuple(sig), []).append(c)
    members: list[tuple[int, ...]] = []
    class_conflicts: list[set[int]] = [set() for _ in conflicts]
    for sig, comps in by_sig.items():
        index = len(members)
        members.append(tuple(sorted(comps)))
        for k in sig:
            class_conflicts[k].add(index)
    return Classes(members, [frozenset(c) for c in class_conflicts])


def parts_of(conflicts: list[frozenset[int]], n_classes: int) -> list[list[int]]:
    """Group conflict indices into independent parts (union-find)."""
    parent = list(range(n_classes))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for conflict in conflicts:
        it = iter(conflict)
        first = find(next(it))
        for other in it:
            root = find(other)
            if root != first:
                parent[root] = first
    parts: dict[int, list[int]] = {}
    for k, conflict in enumerate(conflicts):
        parts.setdefault(find(next(iter(conflict))), []).append(k)
    return sorted(parts.values(), key=lambda p: p[0])


def min_card_part(conflicts: list[frozenset[int]]) -> list[tuple[int, ...]]:
    """All minimal-cardinality hitting sets (of classes) of one part."""
    common = frozenset.intersection(*conflicts)
    if common:
        return [(c,) for c in sorted(common)]
    k = max(2, _disjoint_bound(conflicts, frozenset()))
    while True:
        found = list(_search(conflicts, k))
        if found:
            return found
        k += 1


def _disjoint_bound(conflicts: list[frozenset[int]], hit: frozenset[int]) -> int:
    """Number of pairwise disjoint unhit conflicts (greedy): a lower bound."""
    used: set[int] = set()
    count = 0
    for conflict in sorted(conflicts, key=len):
        if conflict & hit or conflict & used:
            continue
        used.update(conflict)
        count += 1
    return count


def _search(conflicts: list[frozenset[int]], k: int) -> Iterator[tuple[int, ...]]:
    """Every hitting set of exactly ``k`` classes that is reached by
    branching, each once; minimality holds because no smaller one exists."""
    ordered = sorted(conflicts, key=len)

    def rec(chosen: tuple[int, ...], excluded: frozenset[int]) -> Iterator[tuple[int, ...]]:
        chosen_set = frozenset(chosen)
        unhit = [c for c in ordered if not (c & chosen_set)]
        if not unhit:
            if len(chosen) == k:
                yield tuple(sorted(chosen))
            return
        budget = k - len(chosen)
        if budget <= 0 or _disjoint_bound(unhit, frozenset()) > budget:
            return
        pick = min(unhit, key=lambda c: len(c - excluded))
        options = sorted(pick - excluded)
        for i, cls in enumerate(options):
            yield from rec(chosen + (cls,), excluded | frozenset(options[:i]))

    yield from rec((), frozenset())


def subset_minimal(conflicts: list[frozenset[int]], max_size: int) -> list[tuple[int, ...]]:
    """All subset-minimal hitting sets (of classes) with at most
    ``max_size`` elements, smallest first."""
    found: list[tuple[int, ...]] = []
    seen: set[frozenset[int]] = set()
    ordered = sorted(conflicts, key=len)

    def minimal(candidate: frozenset[int]) -> bool:
        for cls in candidate:
            rest = candidate - {cls}
            if all(c & rest for c in ordered):
                return False
        return True

    def rec(chosen: frozenset[int], excluded: frozenset[int]) -> None:
        unhit = [c for c in ordered if not (c & chosen)]
        if not unhit:
            if chosen not in seen and minimal(chosen):
                seen.add(chosen)
                found.append(tuple(sorted(chosen)))
            return
        if len(chosen) >= max_size:
            return
        pick = min(unhit, key=lambda c: len(c - excluded))
        options = sorted(pick - excluded)
        for i, cls in enumerate(options):
            rec(chosen | {cls}, excluded | frozenset(options[:i]))

    if conflicts:
        rec(frozenset(), frozenset())
    return sorted(found, key=lambda s: (len(s), s))
