"""What learning found besides the bus, and what files tell about it: the
records the draft is written from."""

from __future__ import annotations

from dataclasses import dataclass, field

from .stats import GapStats


@dataclass
class Names:
    """What EDS and DBC files tell about the bus (all optional)."""

    nodes: dict[int, str] = field(default_factory=dict)  # node_id -> name (EDS product name)
    eds: dict[int, str] = field(default_factory=dict)  # node_id -> EDS path as the model writes it
    pdos: dict[int, tuple[int, str]] = field(default_factory=dict)  # COB-ID -> (node_id, "tpdo1")
    messages: dict[tuple[int, bool], tuple[str, str | None]] = field(default_factory=dict)
    # (frame id, extended) -> (DBC message name, its sender or None)


@dataclass
class LearnedService:
    name: str
    backend: str  # process or systemd
    pattern: str | None = None  # --service NAME=PATTERN
    unit: str | None = None
    argv: list[str] | None = None  # the process's command line, where found
    cwd: str | None = None
    pid: int | None = None
    samples: int = 0
    alive_samples: int = 0
    progress: GapStats | None = None  # gaps between CPU-time advances
    cpu_advanced: bool = False


@dataclass
class LearnedTopic:
    topic: str
    gaps: GapStats = field(default_factory=GapStats)
    messages: int = 0
    last: float | None = None


@dataclass
class LearnedCall:
    topic: str  # the call's topic (without /request, /response)
    requests: GapStats = field(default_factory=GapStats)
    answers: GapStats = field(default_factory=GapStats)  # request -> response latency
    calls: int = 0
    answered: int = 0
    last: float | None = None


@dataclass
class LearnedBroker:
    host: str
    port: int
    duration_s: float
    events: dict[str, LearnedTopic] = field(default_factory=dict)
    calls: dict[str, LearnedCall] = field(default_factory=dict)
