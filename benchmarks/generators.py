"""Random diagnosis problems for the benchmark (and its tests).

Four families of models, built directly as :class:`candiag.model.Model`
objects (no YAML), each deterministic in ``(family, n, seed)``:

``layered``
    A layered dependency DAG of services: ``L = clamp(round(log2 n), 3, 12)``
    layers, layer 0 are sources (no inputs), every other service consumes
    1 to 3 connections (fan-in up to 3), 70 % of them from the layer just
    below and the rest from any lower layer. A fifth of the services have
    two outputs, each of which needs only part of what the service consumes
    (a narrowed ``I(y)``). Calls (strong), events and resources (weak).
``tree``
    An in-tree (aggregation tree, e.g. sensors -> fusion -> planner): a
    random recursive tree, node ``i`` attaches to a uniformly chosen earlier
    node as a child; every node produces one connection consumed by its
    parent whose inputs are the outputs of its children.
``fleet``
    Independent robots, each a small robot model like ``models/robot.yaml``:
    a CAN bus and (from 12 components on) a broker, both with fault mode
    ``all_outputs_fail``; CANopen nodes each send a heartbeat and a TPDO
    (which needs the driver's SYNC) over the bus; a CAN driver service
    consumes the frames and serves one call per node over the broker; the
    remaining services form a small layered DAG (fan-in up to 3) over the
    driver's calls, also carried over the broker. Scaling: at n >= 1,000
    there are ``n // 100`` robots of 100 components (100 x 100 at 10,000,
    10 x 100 at 1,000); below that ``isqrt(n)`` robots share the n
    components evenly (10 x 10 at 100, 3 robots of 5 at 15).
``canhub``
    One CAN bus (``all_outputs_fail``) shared by many nodes. A master
    service sends SYNC over the bus; each node sends a heartbeat (no inputs)
    and a TPDO (needs SYNC) over the bus; ``s = clamp(n // 50, 2, 64)``
    services consume the frames (each TPDO goes to one service, sometimes
    two; the node's heartbeat goes to the same service, but a service's
    output needs only its TPDOs), and one supervisor (the last service)
    consumes every other service's output.
``canhub_bus``
    The same models as ``canhub``, but the bus is always one of the ``k``
    faults (a dead bus: every frame silent, so no frame exonerates it). A
    uniform draw almost never picks the bus, yet it is the failure the
    ``all_outputs_fail`` mode exists for.

Observers: every connection is watched with probability ``p_obs`` drawn
per model from [0.30, 0.60] (periodic events, periodic calls, half of them
with the client as an ``extra`` component, periodic frames, heartbeats);
about 15 % of the services get a component observer (alive, threads or
progress), some nodes an EMCY observer and some buses a bus-state observer.

Faults: :func:`inject` picks ``k`` distinct components and computes the
observer states with :func:`candiag.simulate.observations` (crash mode);
a draw that violates no observer is redrawn.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from types import MappingProxyType

from candiag.model.types import (
    DEFAULT_FAULT_MODES,
    DEFAULT_PRIORS,
    Component,
    Connection,
    ConnectionType,
    FaultMode,
    Kind,
    Model,
    Observer,
    ObserverType,
    default_modes,
)
from candiag.simulate import observations

FAMILIES = ("layered", "tree", "fleet", "canhub", "canhub_bus")
#: scenarios on another family's models: family -> (model family, components
#: that are always among the faults)
SCENARIOS = {"canhub_bus": ("canhub", ("can0",))}
SIZES = (15, 100, 1000, 10000)
MAX_FAULTS = 5

_COMP_OBSERVER_TYPES = (ObserverType.ALIVE, ObserverType.THREADS, ObserverType.PROGRESS)


class _Builder:
    """Accumulates components and connections; observers are added at the
    end by :meth:`build`."""

    def __init__(self, rng: random.Random) -> None:
        self.rng = rng
        self.components: dict[str, Component] = {}
        # id -> [type, producer, inputs, via, consumers (dict as ordered set), heartbeat?]
        self.conns: dict[str, list] = {}

    def comp(self, cid: str, kind: Kind, fault_mode: FaultMode | None = None) -> str:
        assert cid not in self.components, cid
        prior = DEFAULT_PRIORS[kind] * self.rng.uniform(0.5, 2.0)
        self.components[cid] = Component(
            cid, kind, prior, fault_mode if fault_mode is not None else DEFAULT_FAULT_MODES[kind],
            modes=default_modes(kind, prior) if fault_mode is None else ())
        return cid

    def conn(self, cid: str, ctype: ConnectionType, producer: str, inputs: tuple[str, ...] = (),
             via: str | None = None, heartbeat: bool = False) -> str:
        assert cid not in self.conns, cid
        for x in inputs:
            self.consume(x, producer)
        self.conns[cid] = [ctype, producer, tuple(inputs), via, {}, heartbeat]
        return cid

    def consume(self, cid: str, consumer: str) -> None:
        self.conns[cid][4][consumer] = None

    def services_dag(self, services: list[str], base: list[str], via: str | None,
                     prefix: str) -> None:
        """A layered DAG over ``services``; layer 0 consumes from ``base``
        (may be empty: sources), fan-in up to 3."""
        rng = self.rng
        n = len(services)
        n_layers = min(n, max(3, min(12, round(math.log2(n))))) if n > 1 else 1
        # layer sizes as even as possible
        layers: list[list[str]] = []
        start = 0
        for i in range(n_layers):
            size = n // n_layers + (1 if i < n % n_layers else 0)
            layers.append(services[start:start + size])
            start += size
        outputs_by_layer: list[list[str]] = []
        below: list[str] = []  # outputs of every layer under the previous one
        for li, layer in enumerate(layers):
            produced: list[str] = []
            if li == 0:
                pool_near, pool_far = base, []
            else:
                pool_near = outputs_by_layer[li - 1]
                pool_far = below
            for s in layer:
                fan_in = rng.choices((1, 2, 3), (0.35, 0.35, 0.30))[0] if (pool_near or pool_far) else 0
                chosen: list[str] = []
                for _ in range(fan_in):
                    pool = pool_far if (pool_far and rng.random() < 0.3) else (pool_near or pool_far)
                    x = rng.choice(pool)
                    if x not in chosen:
                        chosen.append(x)
                for x in chosen:
                    self.consume(x, s)
                n_out = 2 if rng.random() < 0.2 else 1
                for j in range(n_out):
                    if n_out == 2 and len(chosen) >= 2:
                        inputs = tuple(x for x in chosen if rng.random() < 0.6) or (chosen[j % len(chosen)],)
                    else:
                        inputs = tuple(chosen)
                    ctype = rng.choices((ConnectionType.EVENT, ConnectionType.CALL, ConnectionType.RESOURCE),
                                        (0.55, 0.35, 0.10))[0]
                    produced.append(self.conn(f"{prefix}{s}.{j}", ctype, s, inputs, via))
            if li > 0:
                below = below + outputs_by_layer[li - 1]
            outputs_by_layer.append(produced)

    def build(self, name: str, p_obs: float, p_comp_obs: float = 0.15) -> Model:
        rng = self.rng
        connections: dict[str, Connection] = {}
        for cid, (ctype, producer, inputs, via, consumers, _hb) in self.conns.items():
            connections[cid] = Connection(
                cid, ctype, producer, tuple(consumers), ctype.strong_by_default, inputs, via)
        observers: dict[str, Observer] = {}
        for cid, (ctype, producer, inputs, via, consumers, hb) in self.conns.items():
            if rng.random() >= p_obs:
                continue
            oid = f"o:{cid}"
            extra: tuple[str, ...] = ()
            if ctype is ConnectionType.FRAME:
                otype = ObserverType.HEARTBEAT if hb else ObserverType.PERIODIC_FRAME
            elif ctype is ConnectionType.EVENT:
                otype = rng.choice((ObserverType.PERIODIC_EVENT, ObserverType.CONDITIONAL_EVENT))
            else:
                otype = ObserverType.PERIODIC_CALL
                clients = [c for c in consumers if c != producer]
                if ctype is ConnectionType.CALL and clients and rng.random() < 0.5:
                    extra = (rng.choice(clients),)
            observers[oid] = Observer(oid, otype, connection=cid, extra=extra,
                                      params=MappingProxyType({"max_gap_ms": 200}))
        for cid, comp in self.components.items():
            if comp.kind is Kind.SERVICE and rng.random() < p_comp_obs:
                otype = rng.choice(_COMP_OBSERVER_TYPES)
            elif comp.kind is Kind.CANOPEN_NODE and rng.random() < p_comp_obs / 3:
                otype = ObserverType.EMCY
            elif comp.kind is Kind.BUS and rng.random() < 0.3:
                otype = ObserverType.BUS_STATE
            else:
                continue
            oid = f"o:{cid}:{otype.value}"
            observers[oid] = Observer(oid, otype, component=cid)
        return Model(name, MappingProxyType(self.components), MappingProxyType(connections),
                     MappingProxyType(observers))


# -- families -----------------------------------------------------------------

def _layered(b: _Builder, n: int) -> None:
    b.services_dag([b.comp(f"s{i}", Kind.SERVICE) for i in range(n)], [], None, "")


def _tree(b: _Builder, n: int) -> None:
    rng = b.rng
    ids = [b.comp(f"t{i}", Kind.SERVICE) for i in range(n)]
    children: list[list[int]] = [[] for _ in range(n)]
    for i in range(1, n):
        children[rng.randrange(i)].append(i)
    # outputs bottom-up (children have larger indices than their parent)
    for i in range(n - 1, -1, -1):
        ctype = ConnectionType.CALL if rng.random() < 0.3 else ConnectionType.EVENT
        b.conn(f"t{i}.out", ctype, ids[i], tuple(f"t{c}.out" for c in children[i]))


def _robot(b: _Builder, m: int, prefix: str) -> None:
    """One robot of ``m`` components (ids prefixed)."""
    rng = b.rng
    left = m
    bus = broker = None
    if m >= 4:
        bus = b.comp(f"{prefix}can0", Kind.BUS)
        left -= 1
    if m >= 12:
        broker = b.comp(f"{prefix}mqtt", Kind.BROKER)
        left -= 1
    n_nodes = max(1, m // 6) if bus is not None else 0
    n_nodes = min(n_nodes, left - 1)
    nodes = [b.comp(f"{prefix}n{i}", Kind.CANOPEN_NODE) for i in range(n_nodes)]
    left -= n_nodes
    services = [b.comp(f"{prefix}s{i}", Kind.SERVICE) for i in range(left)]
    base: list[str] = []
    rest = services
    if nodes:
        driver, rest = services[0], services[1:]
        sync = b.conn(f"{prefix}SYNC", ConnectionType.FRAME, driver, (), bus)
        for node in nodes:
            b.consume(sync, node)
            hb = b.conn(f"{prefix}{node[len(prefix):]}.heartbeat", ConnectionType.FRAME, node, (), bus,
                        heartbeat=True)
            tpdo = b.conn(f"{prefix}{node[len(prefix):]}.tpdo1", ConnectionType.FRAME, node, (sync,), bus)
            b.consume(hb, driver)
            b.consume(tpdo, driver)
            base.append(b.conn(f"{prefix}{driver[len(prefix):]}.{node[len(prefix):]}",
                               ConnectionType.CALL, driver, (tpdo,), broker))
    if rest:
        b.services_dag(rest, base, broker, prefix)
    del rng


def _fleet_layout(n: int) -> list[int]:
    """Components per robot (see the module docstring)."""
    robots = n // 100 if n >= 1000 else max(1, math.isqrt(n))
    return [n // robots + (1 if i < n % robots else 0) for i in range(robots)]


def _fleet(b: _Builder, n: int) -> None:
    for r, m in enumerate(_fleet_layout(n)):
        _robot(b, m, f"r{r}.")


def _canhub(b: _Builder, n: int) -> None:
    rng = b.rng
    s = max(2, min(64, n // 50))
    bus = b.comp("can0", Kind.BUS)
    services = [b.comp(f"svc{i}", Kind.SERVICE) for i in range(s)]
    nodes = [b.comp(f"node{i}", Kind.CANOPEN_NODE) for i in range(n - 1 - s)]
    master, supervisor = services[0], services[-1]
    workers = services[:-1]  # the master also consumes frames
    sync = b.conn("SYNC", ConnectionType.FRAME, master, (), bus)
    tpdos: dict[str, list[str]] = {w: [] for w in workers}
    for node in nodes:
        b.consume(sync, node)
        hb = b.conn(f"{node}.heartbeat", ConnectionType.FRAME, node, (), bus, heartbeat=True)
        tpdo = b.conn(f"{node}.tpdo1", ConnectionType.FRAME, node, (sync,), bus)
        owners = [rng.choice(workers)]
        if rng.random() < 0.15:
            other = rng.choice(workers)
            if other not in owners:
                owners.append(other)
        for w in owners:
            tpdos[w].append(tpdo)
        b.consume(hb, owners[0])
    outs = []
    for w in workers:
        ctype = ConnectionType.CALL if rng.random() < 0.5 else ConnectionType.EVENT
        outs.append(b.conn(f"{w}.out", ctype, w, tuple(tpdos[w])))
    b.conn(f"{supervisor}.out", ConnectionType.EVENT, supervisor, tuple(outs))


_FAMILY_BUILDERS = {"layered": _layered, "tree": _tree, "fleet": _fleet, "canhub": _canhub}
#: the smallest model of each family (a CAN hub: bus, master, supervisor, node)
MIN_SIZE = {"layered": 1, "tree": 1, "fleet": 1, "canhub": 4, "canhub_bus": 4}


def generate(family: str, n: int, seed: int) -> Model:
    """A model of ``family`` with exactly ``n`` components."""
    family = SCENARIOS.get(family, (family,))[0]
    if family not in _FAMILY_BUILDERS:
        raise ValueError(f"unknown family {family!r}; known: {', '.join(FAMILIES)}")
    if n < MIN_SIZE[family]:
        raise ValueError(f"family {family} needs at least {MIN_SIZE[family]} components, got {n}")
    rng = random.Random(f"{family}/{n}/{seed}")
    b = _Builder(rng)
    _FAMILY_BUILDERS[family](b, n)
    assert len(b.components) == n, (family, n, len(b.components))
    return b.build(f"{family}-{n}-{seed}", p_obs=rng.uniform(0.30, 0.60))


@dataclass(frozen=True)
class Problem:
    family: str
    n: int
    seed: int
    k: int
    faults: tuple[str, ...]
    observations: dict[str, str]


def inject(model: Model, k: int, rng: random.Random, attempts: int = 200,
           required: tuple[str, ...] = ()) -> tuple[tuple[str, ...], dict[str, str]] | None:
    """``k`` distinct faulty components (crash; ``required`` ones always
    among them) and the observer states they give, such that at least one
    observer is violated; None if no draw in ``attempts`` does (or k does
    not fit)."""
    comps = [c for c in model.components if c not in required]
    if k > len(comps) + len(required) or len(required) > k:
        return None
    for _ in range(attempts):
        faults = tuple(sorted(tuple(required) + tuple(rng.sample(comps, k - len(required)))))
        obs = observations(model, set(faults))
        if any(v == "violated" for v in obs.values()):
            return faults, obs
    return None


def problem(family: str, n: int, seed: int, k: int, model: Model | None = None) -> Problem | None:
    """The benchmark problem of one cell and seed (the model is generated
    unless given)."""
    model = model if model is not None else generate(family, n, seed)
    found = inject(model, k, random.Random(f"faults/{family}/{n}/{seed}/{k}"),
                   required=SCENARIOS.get(family, (family, ()))[1])
    if found is None:
        return None
    return Problem(family, n, seed, k, found[0], found[1])
