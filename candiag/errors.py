"""The exceptions of candiag: one root, a few children.

::

    CandiagError
     +-- ModelError         a model file is broken (every problem at once)
     +-- ObservationError   observations name unknown observers or states
     +-- AdapterError       a bus, process or broker failed at the edge
          +-- LogError      a recorded bus log cannot be read (candiag.buslog)
"""

from __future__ import annotations


class CandiagError(Exception):
    """Root of every error candiag raises on purpose."""


class ModelError(CandiagError):
    """A model is broken. ``problems`` holds one line per problem, in the
    form ``FILE:LINE:COL: path.in.doc: expected WHAT, got VALUE``."""

    def __init__(self, problems: list[str]) -> None:
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


class ObservationError(CandiagError):
    """Observations that do not fit the model (unknown observer ids, bad
    states)."""


class AdapterError(CandiagError):
    """A failure at the edge: a bus, a process, a broker. Vendor errors are
    chained (``raise AdapterError(...) from exc``)."""
