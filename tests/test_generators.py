"""The benchmark's problem generator (benchmarks/generators.py): its models
are valid, and on small problems the kernel's minimal cardinality and exact
count agree with an independent brute force over component subsets."""

from __future__ import annotations

import itertools
import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))

import generators as gen  # noqa: E402

from candiag.diagnosis.kernel import Kernel  # noqa: E402
from candiag.model.types import FaultMode, Kind, Model  # noqa: E402

# -- validity -----------------------------------------------------------------


def _topological(model: Model) -> bool:
    """True if the input relation (x -> y for x in I(y)) has no cycle."""
    indeg = {cid: 0 for cid in model.connections}
    users: dict[str, list[str]] = {cid: [] for cid in model.connections}
    for conn in model.connections.values():
        for x in conn.inputs:
            indeg[conn.id] += 1
            users[x].append(conn.id)
    ready = [c for c, d in indeg.items() if d == 0]
    seen = 0
    while ready:
        c = ready.pop()
        seen += 1
        for u in users[c]:
            indeg[u] -= 1
            if indeg[u] == 0:
                ready.append(u)
    return seen == len(model.connections)


def check_valid(model: Model, n: int) -> None:
    assert len(model.components) == n
    all_ids = list(model.components) + list(model.connections) + list(model.observers)
    assert len(all_ids) == len(set(all_ids)), "ids must be unique across components, connections, observers"
    for cid, comp in model.components.items():
        assert comp.id == cid and 0 < comp.prior < 1
    for cid, conn in model.connections.items():
        assert conn.id == cid
        assert conn.producer in model.components
        assert conn.via is None or model.components[conn.via].kind in (Kind.BUS, Kind.BROKER)
        assert len(set(conn.inputs)) == len(conn.inputs)
        for x in conn.inputs:
            assert x in model.connections and x != cid
            # an input is something the producer consumes
            assert conn.producer in model.connections[x].consumers
        for c in conn.consumers:
            assert c in model.components
        assert conn.strong == conn.type.strong_by_default
    assert _topological(model), "inputs must be acyclic"
    for oid, obs in model.observers.items():
        assert obs.id == oid
        assert (obs.connection is None) != (obs.component is None)
        if obs.connection is not None:
            assert obs.connection in model.connections
        else:
            assert obs.component in model.components
        for e in obs.extra:
            assert e in model.components
    # a realistic fraction of the connections is watched
    watched = {o.connection for o in model.observers.values() if o.connection is not None}
    if len(model.connections) >= 100:
        assert 0.2 <= len(watched) / len(model.connections) <= 0.7


@pytest.mark.parametrize("family", gen.FAMILIES)
@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 15, 100, 1000])
def test_models_are_valid(family: str, n: int) -> None:
    if n < gen.MIN_SIZE[family]:
        with pytest.raises(ValueError):
            gen.generate(family, n, 0)
        return
    for seed in range(3 if n <= 100 else 1):
        check_valid(gen.generate(family, n, seed), n)


@pytest.mark.parametrize("family", gen.FAMILIES)
def test_models_are_valid_at_10000(family: str) -> None:
    check_valid(gen.generate(family, 10000, 0), 10000)


@pytest.mark.parametrize("family", gen.FAMILIES)
def test_deterministic(family: str) -> None:
    a, b = gen.generate(family, 100, 7), gen.generate(family, 100, 7)
    assert dict(a.components) == dict(b.components)
    assert dict(a.connections) == dict(b.connections)
    assert dict(a.observers) == dict(b.observers)
    c = gen.generate(family, 100, 8)
    assert dict(a.connections) != dict(c.connections) or dict(a.observers) != dict(c.observers)


def test_family_shapes() -> None:
    layered = gen.generate("layered", 1000, 0)
    for comp in layered.components:
        assert len(layered.consumed(comp)) <= 3, "fan-in up to 3"
    tree = gen.generate("tree", 1000, 0)
    for comp in tree.components:
        assert len(tree.outputs(comp)) == 1
    assert sum(1 for c in tree.connections.values() if not c.consumers) == 1  # the root
    assert all(len(c.consumers) <= 1 for c in tree.connections.values())
    fleet = gen.generate("fleet", 10000, 0)
    assert gen._fleet_layout(10000) == [100] * 100
    assert gen._fleet_layout(1000) == [100] * 10
    assert gen._fleet_layout(100) == [10] * 10
    assert sum(gen._fleet_layout(15)) == 15
    for conn in fleet.connections.values():
        robot = conn.producer.split(".")[0]
        assert all(x.split(".")[0] == robot for x in conn.inputs)
        assert all(c.split(".")[0] == robot for c in conn.consumers)
        assert conn.via is None or conn.via.split(".")[0] == robot
    hub = gen.generate("canhub", 1000, 0)
    buses = [c for c in hub.components.values() if c.kind is Kind.BUS]
    assert len(buses) == 1 and buses[0].fault_mode is FaultMode.ALL_OUTPUTS_FAIL
    frames = [c for c in hub.connections.values() if c.type.value == "frame"]
    assert len(frames) > 900 and all(f.via == buses[0].id for f in frames)


@pytest.mark.parametrize("family", gen.FAMILIES)
def test_inject(family: str) -> None:
    model = gen.generate(family, 100, 0)
    for k in range(1, 6):
        found = gen.problem(family, 100, 0, k, model)
        assert found is not None
        faults, obs = found.faults, found.observations
        if family == "canhub_bus":
            assert "can0" in faults
        assert len(set(faults)) == k and all(f in model.components for f in faults)
        assert set(obs) == set(model.observers)
        assert "violated" in obs.values()


# -- the kernel against a brute force -------------------------------------------


def _predicted_ok(model: Model, abnormal: set[str], facts: set[str]) -> set[str]:
    """Least fixpoint of the Horn clauses with AB = ``abnormal`` and the
    observed ok(y) as facts."""
    ok = set(facts)
    changed = True
    while changed:
        changed = False
        for conn in model.connections.values():
            if conn.id in ok or conn.producer in abnormal or (conn.via is not None and conn.via in abnormal):
                continue
            if all(x in ok for x in conn.inputs):
                ok.add(conn.id)
                changed = True
    return ok


def consistent(model: Model, obs: dict[str, str], abnormal: set[str]) -> bool:
    facts = {model.observers[o].connection for o, s in obs.items()
             if s == "ok" and model.observers[o].connection is not None}
    ok = _predicted_ok(model, abnormal, facts)
    for oid, state in obs.items():
        o = model.observers[oid]
        if o.connection is not None:
            conn = model.connections[o.connection]
            if state == "violated":
                if conn.id in ok and not any(e in abnormal for e in o.extra):
                    return False
        elif state == "violated" and o.component not in abnormal:
            return False
    # each abnormal component in one of its modes that the observations leave
    return all(any(_mode_left(model, obs, c, ok, m) for m in model.components[c].fault_modes)
               for c in abnormal)


def _mode_left(model: Model, obs: dict[str, str], c: str, ok: set[str], mode) -> bool:
    if mode.outputs_fail and any((conn.producer == c or conn.via == c) and conn.id in ok
                                 for conn in model.connections.values()):
        return False  # it fails every direct output, and one is ok
    if mode.seen_by and not any(
            s == "violated" and model.observers[o].component == c and model.observers[o].connection is None
            and model.observers[o].type in mode.seen_by for o, s in obs.items()):
        return False  # it shows on those observers, and none is violated
    return True


def brute_force(model: Model, obs: dict[str, str]) -> tuple[int, list[tuple[str, ...]]]:
    """Minimal cardinality and every consistent set of that size."""
    comps = sorted(model.components)
    for size in range(len(comps) + 1):
        found = [d for d in itertools.combinations(comps, size) if consistent(model, obs, set(d))]
        if found:
            return size, found
    raise AssertionError("no consistent diagnosis")


def _small_cases() -> list[tuple[str, int, int, int]]:
    cases = []
    for family in gen.FAMILIES:
        for n in (6, 10, 15):
            for seed in range(3):
                for k in (1, 2, 3):
                    cases.append((family, n, seed, k))
    return cases


SMALL = _small_cases()
assert len(SMALL) >= 30


@pytest.mark.parametrize("family,n,seed,k", SMALL)
def test_kernel_matches_brute_force(family: str, n: int, seed: int, k: int) -> None:
    model = gen.generate(family, n, seed)
    problem = gen.problem(family, n, seed, k, model)
    assert problem is not None
    obs = problem.observations
    assert consistent(model, obs, set(problem.faults)), "the injected faults explain the observations"
    card, expected = brute_force(model, obs)
    r = Kernel(model).diagnose(obs)
    assert r.cardinality == card, (problem.faults, r.conflicts)
    assert r.count == len(expected)
    got = sorted(tuple(sorted(d.components)) for d in r.diagnoses(None))
    assert got == sorted(expected)
    assert len(r.first()) == card


def test_brute_force_sees_exoneration() -> None:
    """Sanity of the reference: a bus with an ok frame is not a diagnosis."""
    model = gen.generate("canhub", 15, 0)
    obs = gen.observations(model, {"can0"})
    assert not any(s == "ok" for o, s in obs.items()
                   if model.observers[o].connection is not None
                   and model.connections[model.observers[o].connection].via == "can0")
    assert consistent(model, obs, {"can0"})
    ok_frame = next(o for o in model.observers.values() if o.connection is not None
                    and model.connections[o.connection].via == "can0")
    obs2 = dict(obs)
    obs2[ok_frame.id] = "ok"
    assert not consistent(model, obs2, {"can0"})


# -- the benchmark's peer encoding against the brute force ------------------------

def test_peer_matches_brute_force() -> None:
    pytest.importorskip("pysat")
    import diagnosis as bench

    for family, n, seed, k in SMALL[::3]:
        model = gen.generate(family, n, seed)
        problem = gen.problem(family, n, seed, k, model)
        assert problem is not None
        card, _ = brute_force(model, problem.observations)
        assert bench.PeerEncoding(model).solve(problem.observations, "g3") == card


def _with_errors_on_the_buses(model: Model, obs: dict[str, str]) -> dict[str, str] | None:
    """The problem's observations with every bus-state observer violated
    (error frames while frames still pass): None where the model has none."""
    states = [o for o, spec in model.observers.items() if spec.type.value == "bus_state"]
    return {**obs, **{o: "violated" for o in states}} if states else None


def test_kernel_and_peer_match_brute_force_with_degraded_buses() -> None:
    pytest.importorskip("pysat")
    import diagnosis as bench

    checked = degraded = 0
    for family, n, seed, k in SMALL:
        model = gen.generate(family, n, seed)
        problem = gen.problem(family, n, seed, k, model)
        assert problem is not None
        obs = _with_errors_on_the_buses(model, problem.observations)
        if obs is None:
            continue
        card, expected = brute_force(model, obs)
        r = Kernel(model).diagnose(obs)
        assert (r.cardinality, r.count) == (card, len(expected)), (family, n, seed, k)
        assert sorted(tuple(sorted(d.components)) for d in r.diagnoses(None)) == sorted(expected)
        assert bench.PeerEncoding(model).solve(obs, "g3") == card
        checked += 1
        degraded += any(m == "degraded" for d in r.diagnoses(None) for m in d.modes)
    assert checked >= 10 and degraded >= 5, (checked, degraded)


# -- the modes a diagnosis names, against the brute force ---------------------------

_BUS_MODES = (  # (name, prior factor, outputs_fail, seen by the bus state), in the model's order
    (("dead", 1.0, True, False), ("degraded", 0.5, False, True)),  # the default
    (("dead", 1.0, True, False), ("degraded", 3.0, False, True)),  # degraded the likelier
    (("degraded", 2.0, False, True), ("dead", 1.0, True, False), ("flaky", 0.1, False, False)),
    (("degraded", 1.0, False, True),),  # only seen: exonerated unless its bus state is violated
    (("dead", 1.0, True, True), ("dead_quiet", 0.5, True, False)),  # fails everything and is seen
)


def _with_bus_modes(model: Model, variant: int) -> Model:
    import dataclasses

    from candiag.model.types import Mode, ObserverType

    components = dict(model.components)
    for cid, comp in model.components.items():
        if comp.kind is Kind.BUS:
            seen_by = frozenset({ObserverType.BUS_STATE})
            components[cid] = dataclasses.replace(comp, modes=tuple(
                Mode(name, comp.prior * factor, fail, seen_by if seen else frozenset())
                for name, factor, fail, seen in _BUS_MODES[variant]))
    return dataclasses.replace(model, components=components)


def _best_mode_left(model: Model, obs: dict[str, str], c: str, ok: set[str]):
    left = [m for m in model.components[c].fault_modes if _mode_left(model, obs, c, ok, m)]
    return max(left, key=lambda m: m.prior)  # the first of equals, as the kernel


def test_each_diagnosis_names_the_best_mode_the_observations_leave() -> None:
    """Buses with their modes in every order the kernel treats apart (the
    likeliest refuted by an ok frame or by a quiet bus state, a weak mode
    after them, a mode only seen, one that fails and is seen), the bus
    states violated, ok or unknown: the diagnoses, each one's modes and its
    log-odds are the brute force's."""
    import math
    import random

    rng = random.Random(13)
    checked = renamed = 0
    for family, n, seed, k in SMALL:
        if family not in ("canhub", "canhub_bus", "fleet") or n > 10:
            continue
        base = gen.generate(family, n, seed)
        problem = gen.problem(family, n, seed, k, base)
        assert problem is not None
        for variant in range(len(_BUS_MODES)):
            model = _with_bus_modes(base, variant)
            obs = dict(problem.observations)
            for o, spec in model.observers.items():
                if spec.type.value == "bus_state":
                    obs[o] = rng.choice(("violated", "ok", "unknown"))
            try:
                card, expected = brute_force(model, obs)
            except AssertionError:  # nothing explains it: the kernel says so
                assert Kernel(model).diagnose(obs).unexplained
                continue
            r = Kernel(model).diagnose(obs)
            assert (r.cardinality, r.count) == (card, len(expected)), (family, n, seed, k, variant)
            facts = {model.observers[o].connection for o, s in obs.items()
                     if s == "ok" and model.observers[o].connection is not None}
            for d in r.diagnoses(None):
                ok = _predicted_ok(model, set(d.components), facts)
                best = [_best_mode_left(model, obs, c, ok) for c in d.components]
                assert d.modes == tuple(m.name for m in best), (family, n, seed, k, variant, d)
                assert d.log_odds == pytest.approx(sum(math.log(m.prior / (1 - m.prior)) for m in best))
                renamed += any(m.name != model.components[c].best_mode.name
                               for c, m in zip(d.components, best))
            checked += 1
    assert checked >= 60 and renamed >= 5, (checked, renamed)
