"""One learning run: the sources a request names, for its duration, into
a draft (:func:`learn`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..errors import CandiagError
from . import sources
from .bus import BusLearner
from .draft import Draft, draft
from .records import Names


@dataclass
class LearnRequest:
    logs: list[str] = field(default_factory=list)
    interface: str | None = None
    channel: str | None = None
    duration: float | None = None
    broker: tuple[str, int] | None = None
    topics: str = "#"
    services: list[tuple[str, str]] = field(default_factory=list)  # (name, pattern)
    units: list[str] = field(default_factory=list)
    eds: list[tuple[int, str]] = field(default_factory=list)  # (node_id, file)
    dbc: list[str] = field(default_factory=list)
    model_dir: Path | None = None  # where the model is written (EDS paths relative to it)
    bus: str = "can0"
    name: str = "learned"

    def problems(self) -> list[str]:
        """What makes the request impossible, as usage errors."""
        out = []
        if self.logs and self.interface:
            out.append("learn from logs or from a live bus (--interface), not both")
        if self.interface and (self.channel is None or self.duration is None):
            out.append("--interface needs --channel and --duration")
        if (self.broker or self.services or self.units) and self.duration is None:
            out.append("--broker, --service and --unit need --duration (how long to listen)")
        names = [n for n, _ in self.services] + [sources.unit_name(u) for u in self.units]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            out.append(f"a service named twice (--service, --unit): {', '.join(twice)}")
        if not (self.logs or self.interface or self.broker or self.services or self.units):
            out.append("nothing to learn from: give LOG files, --interface, --broker, "
                       "--service or --unit")
        return out


def learn(req: LearnRequest) -> Draft:
    """Reads the files, then listens to the live sources for the request's
    duration, and returns the draft."""
    problems = req.problems()
    if problems:
        raise CandiagError("; ".join(problems))
    names = sources.eds_names(req.eds, req.model_dir) if req.eds else Names()
    if req.dbc:
        sources.dbc_names(req.dbc, names)
    learner: BusLearner | None = None
    what = []
    if req.logs:
        learner = BusLearner()
        sources.learn_logs(learner, req.logs)
        what.append(", ".join(Path(p).name for p in req.logs))
    live = req.interface is not None or req.broker or req.services or req.units
    broker = None
    sampler = sources.ProcessSampler(req.services, req.units) if req.services or req.units else None
    if live:
        bus = None
        if req.interface is not None:
            learner = BusLearner()
            bus = sources.open_bus(req.interface, req.channel or "")
            what.append(f"{req.interface} {req.channel} for {req.duration:g} s")
        listener = sources.BrokerListener(*req.broker, req.topics) if req.broker else None
        try:
            sources.listen(bus, learner, req.duration or 0.0,
                           every=sampler.sample if sampler is not None else None)
        finally:
            if bus is not None:
                bus.shutdown()
            if listener is not None:
                broker = listener.stop()
        if req.broker:
            what.append(f"broker {req.broker[0]}:{req.broker[1]} ({req.topics})")
        if sampler is not None:
            what.append(f"{len(sampler.services)} services")
    return draft(learner, bus=req.bus, interface=req.interface,
                 channel=req.channel, names=names,
                 services=sampler.services if sampler is not None else None, broker=broker,
                 source="; ".join(what), name=req.name)
