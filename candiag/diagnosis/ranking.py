"""Lazy best-first enumeration of explicit diagnoses.

Every stream yields items ``(neg_score, names)`` in increasing order, where
``neg_score`` is the negated integer log-odds of the prior and ``names`` the
sorted component ids: the ranking of DESIGN.md (size is equal within the
minimal-cardinality set, then prior, then name). Products and merges stay
ordered because a step to a worse member never improves either key.
"""

from __future__ import annotations

import heapq
from typing import Sequence

Item = tuple[int, tuple[str, ...]]


class Stream:
    """A lazily materialised, sorted sequence of items."""

    def __init__(self) -> None:
        self._items: list[Item] = []
        self._done = False

    def get(self, i: int) -> Item | None:
        while len(self._items) <= i and not self._done:
            item = self._next()
            if item is None:
                self._done = True
            else:
                self._items.append(item)
        return self._items[i] if i < len(self._items) else None

    def _next(self) -> Item | None:  # pragma: no cover - abstract
        raise NotImplementedError


class ListStream(Stream):
    def __init__(self, items: Sequence[Item]) -> None:
        super().__init__()
        self._items = sorted(items)
        self._done = True


class ProductStream(Stream):
    """All combinations of one item from each stream, best first."""

    def __init__(self, streams: Sequence[Stream]) -> None:
        super().__init__()
        self._streams = list(streams)
        self._heap: list[tuple[Item, tuple[int, ...]]] = []
        self._seen: set[tuple[int, ...]] = set()
        start = (0,) * len(self._streams)
        item = self._combine(start)
        if item is not None:
            heapq.heappush(self._heap, (item, start))
            self._seen.add(start)

    def _combine(self, idx: tuple[int, ...]) -> Item | None:
        score = 0
        names: list[str] = []
        for stream, i in zip(self._streams, idx):
            item = stream.get(i)
            if item is None:
                return None
            score += item[0]
            names.extend(item[1])
        return score, tuple(sorted(names))

    def _next(self) -> Item | None:
        if not self._heap:
            return None
        item, idx = heapq.heappop(self._heap)
        for pos in range(len(idx)):
            nxt = idx[:pos] + (idx[pos] + 1,) + idx[pos + 1:]
            if nxt in self._seen:
                continue
            combined = self._combine(nxt)
            if combined is not None:
                self._seen.add(nxt)
                heapq.heappush(self._heap, (combined, nxt))
        return item


class MergeStream(Stream):
    """The union of several sorted streams, best first."""

    def __init__(self, streams: Sequence[Stream]) -> None:
        super().__init__()
        self._streams = list(streams)
        self._heap: list[tuple[Item, int, int]] = []
        for s, stream in enumerate(self._streams):
            item = stream.get(0)
            if item is not None:
                self._heap.append((item, s, 0))
        heapq.heapify(self._heap)

    def _next(self) -> Item | None:
        if not self._heap:
            return None
        item, s, i = heapq.heappop(self._heap)
        nxt = self._streams[s].get(i + 1)
        if nxt is not None:
            heapq.heappush(self._heap, (nxt, s, i + 1))
        return item
