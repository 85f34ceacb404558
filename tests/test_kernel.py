"""The diagnosis kernel: the paper's Figure 2, exoneration, inconsistency,
ranking, counting, and agreement with a brute force on random models."""

from __future__ import annotations

import itertools
import random
import textwrap
from types import MappingProxyType

import pytest

from candiag.diagnosis import Kernel, ObserverState
from candiag.errors import ObservationError
from candiag.model import parse_model
from candiag.model.types import (
    Component, Connection, ConnectionType, FaultMode, Kind, Model, Observer, ObserverType,
)

FIGURE2 = """\
# The paper's Figure 2: CAN serves Sonar and Motion; BE calls Sonar's RangeSensor
services:
  CAN: {run: [can]}
  Sonar: {run: [sonar]}
  Motion: {run: [motion]}
  BE: {run: [be]}
connections:
  CAN_1: {type: call, from: CAN, to: [Sonar]}
  CAN_2: {type: call, from: CAN, to: [Motion]}
  RangeSensor_2: {type: call, from: Sonar, to: [BE]}
  MotionDelta: {type: event, from: Motion, to: [BE]}
observers:
  range_sensor: {type: periodic_call, call: RangeSensor_2, client: BE, max_gap_ms: 300}
  motion_delta: {type: periodic_event, event: MotionDelta, max_gap_ms: 150}
"""


def model_of(text: str):
    return parse_model(textwrap.dedent(text), "test.yaml")


def test_figure2_deadlocked_can_is_the_single_fault():
    kernel = Kernel(model_of(FIGURE2))
    result = kernel.diagnose({"range_sensor": "violated", "motion_delta": "violated"})
    assert [d.components for d in result.diagnoses()] == [("CAN",)]
    assert (result.cardinality, result.count) == (1, 1)
    assert [(c.components, c.observers) for c in result.conflicts] == [
        (("CAN", "Motion"), ("motion_delta",)),
        (("BE", "CAN", "Sonar"), ("range_sensor",)),
    ]
    assert kernel.subset_minimal({"range_sensor": "violated", "motion_delta": "violated"}, 2) == [
        ("CAN",), ("BE", "Motion"), ("Motion", "Sonar")]


def test_no_violation_means_no_fault():
    kernel = Kernel(model_of(FIGURE2))
    for obs in ({}, {"range_sensor": "ok"}, {"motion_delta": ObserverState.UNKNOWN}):
        result = kernel.diagnose(obs)
        assert not result.fault and result.cardinality == 0
        assert [d.components for d in result.diagnoses()] == [()]


def test_an_ok_input_cuts_the_cone():
    kernel = Kernel(model_of(FIGURE2 + "  can2: {type: periodic_call, call: CAN_2, client: Motion, max_gap_ms: 100}\n"))
    result = kernel.diagnose({"motion_delta": "violated", "can2": "ok"})
    assert [d.components for d in result.diagnoses()] == [("Motion",)]


HUB = """\
buses: {can0: {interface: virtual, channel: hub}}
nodes:
  n1: {node_id: 1, bus: can0, heartbeat_ms: 100}
  n2: {node_id: 2, bus: can0, heartbeat_ms: 100}
observers:
  hb1: {type: heartbeat, node: n1}
  hb2: {type: heartbeat, node: n2}
"""


def test_one_healthy_heartbeat_exonerates_the_bus():
    kernel = Kernel(model_of(HUB))
    result = kernel.diagnose({"hb1": "violated", "hb2": "ok"})
    assert [d.components for d in result.diagnoses()] == [("n1",)]
    assert result.exonerated == ("can0",)
    both = kernel.diagnose({"hb1": "violated", "hb2": "violated"})
    assert [d.components for d in both.diagnoses()] == [("can0",)]
    assert both.count == 1


def test_weak_fault_mode_cannot_exonerate():
    kernel = Kernel(model_of(HUB.replace("channel: hub}", "channel: hub, fault_mode: weak}")))
    result = kernel.diagnose({"hb1": "violated", "hb2": "ok"})
    # a node (prior 0.02) is more likely than a bus (0.01)
    assert [d.components for d in result.diagnoses()] == [("n1",), ("can0",)]
    assert result.count == 2 and result.exonerated == ()


def test_inconsistent_observations_are_named_not_a_crash():
    text = """\
        services:
          A: {run: [a], fault_mode: all_outputs_fail}
          B: {run: [b]}
        connections:
          x: {type: event, from: A, to: [B]}
          y: {type: event, from: A, to: [B]}
        observers:
          ox: {type: periodic_event, event: x, max_gap_ms: 10}
          ox2: {type: periodic_event, event: x, max_gap_ms: 10}
          oy: {type: periodic_event, event: y, max_gap_ms: 10}
          alive_b: {type: alive, service: B}
        """
    kernel = Kernel(model_of(text))
    # A works (x ok), so with all_outputs_fail it cannot be why y is silent
    result = kernel.diagnose({"ox": "ok", "oy": "violated", "alive_b": "violated"})
    assert result.inconsistent and result.unexplained == ("oy",)
    assert [d.components for d in result.diagnoses()] == [("B",)]
    # only an unexplained violation: no diagnosis at all, not the empty one of "no fault"
    result = kernel.diagnose({"ox": "ok", "oy": "violated"})
    assert result.inconsistent and result.fault and result.conflicts == ()
    assert (result.count, result.cardinality, result.diagnoses(), result.groups) == (0, 0, [], ())
    healthy = kernel.diagnose({"ox": "ok"})
    assert (healthy.count, healthy.diagnoses()[0].components, healthy.groups) == (1, (), ((),))
    # two observers of one connection disagree: the violation wins
    result = kernel.diagnose({"ox": "ok", "ox2": "violated"})
    assert result.unexplained == () and [d.components for d in result.diagnoses()] == [("A",)]


def test_ties_broken_by_prior_then_name():
    text = """\
        services:
          src: {run: [s], prior: %s}
          mid: {run: [m]}
          zed: {run: [z]}
        connections:
          a: {type: event, from: src, to: [mid]}
          b: {type: event, from: mid, to: [zed]}
          c: {type: event, from: zed}
        observers:
          oc: {type: periodic_event, event: c, max_gap_ms: 10}
        """
    equal = Kernel(model_of(text % 0.05)).diagnose({"oc": "violated"})
    assert [d.components for d in equal.diagnoses()] == [("mid",), ("src",), ("zed",)]
    likely = Kernel(model_of(text % 0.3)).diagnose({"oc": "violated"})
    assert [d.components for d in likely.diagnoses()] == [("src",), ("mid",), ("zed",)]
    assert likely.groups == ((("src", "mid", "zed"),),)


def chain_model(n: int, chains: int = 1) -> Model:
    comps, conns, obs = {}, {}, {}
    for c in range(chains):
        prev = None
        for i in range(n):
            cid = f"c{c}s{i}"
            comps[cid] = Component(cid, Kind.SERVICE, 0.05, FaultMode.WEAK)
            conn = f"c{c}e{i}"
            conns[conn] = Connection(conn, ConnectionType.EVENT, cid, (), False,
                                     (prev,) if prev else ())
            prev = conn
        obs[f"c{c}end"] = Observer(f"c{c}end", ObserverType.PERIODIC_EVENT, connection=prev,
                                   params=MappingProxyType({"max_gap_ms": 10}))
    # consumers for the inputs to be well-formed
    fixed = {}
    for cid, conn in conns.items():
        consumers = tuple(x.producer for x in conns.values() if cid in x.inputs)
        fixed[cid] = Connection(conn.id, conn.type, conn.producer, consumers, False, conn.inputs)
    return Model("chains", comps, fixed, obs)


def test_interchangeable_components_form_one_class_and_parts_multiply():
    one = Kernel(chain_model(5)).diagnose({"c0end": "violated"})
    assert (one.cardinality, one.count) == (1, 5)
    assert len(one.groups) == 1 and len(one.groups[0]) == 1 and len(one.groups[0][0]) == 5
    two = Kernel(chain_model(5, chains=2)).diagnose({"c0end": "violated", "c1end": "violated"})
    assert (two.cardinality, two.count) == (2, 25)
    listed = [d.components for d in two.diagnoses(None)]
    assert len(listed) == 25 == len(set(listed))
    assert listed == sorted(listed)  # equal priors: by name
    big = Kernel(chain_model(2000)).diagnose({"c0end": "violated"})
    assert big.count == 2000 and len(big.diagnoses(10)) == 10


def test_unknown_observer_lists_the_known_ones():
    kernel = Kernel(model_of(FIGURE2))
    with pytest.raises(ObservationError) as info:
        kernel.diagnose({"nope": "violated"})
    assert str(info.value) == "unknown observer nope; known observers: motion_delta, range_sensor"
    with pytest.raises(ObservationError):
        kernel.diagnose({"motion_delta": "broken"})


def test_deterministic_whatever_the_order_of_observations(robot):
    from candiag.simulate import observations

    obs = observations(robot, {"CAN": "hang"})
    kernel = Kernel(robot)
    first = kernel.diagnose(obs)
    items = list(obs.items())
    for seed in range(5):
        random.Random(seed).shuffle(items)
        again = Kernel(robot).diagnose(dict(items))
        assert again.conflicts == first.conflicts
        assert again.diagnoses() == first.diagnoses()
        assert again.groups == first.groups


# -- brute force ---------------------------------------------------------------
def brute_force(model: Model, obs: dict[str, str]) -> list[tuple[str, ...]]:
    """Minimal-cardinality diagnoses by trying every set (tiny models)."""
    comps = sorted(model.components)
    for size in range(len(comps) + 1):
        found = [d for d in itertools.combinations(comps, size) if consistent(model, set(d), obs)]
        if found:
            return found
    return []


def consistent(model: Model, ab: set[str], obs: dict[str, str]) -> bool:
    not_ok = {model.observers[o].connection for o, s in obs.items()
              if s == "violated" and model.observers[o].connection and not model.observers[o].extra}
    ok_fact = {model.observers[o].connection for o, s in obs.items()
               if s == "ok" and model.observers[o].connection} - not_ok
    # forced not ok by fault modes
    for c in ab:
        if model.components[c].fault_mode is FaultMode.ALL_OUTPUTS_FAIL:
            if any(conn.id in ok_fact for conn in model.outputs(c)):
                return False
    # predicted ok: greatest fixpoint over the clauses, facts included
    pred = {cid for cid, conn in model.connections.items()}
    changed = True
    while changed:
        changed = False
        for cid in list(pred):
            conn = model.connections[cid]
            if cid in ok_fact:
                continue
            if conn.producer in ab or conn.via in ab or any(x not in pred for x in conn.inputs):
                pred.discard(cid)
                changed = True
    for oid, state in obs.items():
        o = model.observers[oid]
        if state != "violated":
            continue
        if o.connection is None:
            if o.component not in ab:
                return False
        elif o.connection in pred and not any(x in ab for x in o.extra):
            return False
    return True


def random_model(rng: random.Random, n: int) -> Model:
    comps = {f"s{i}": Component(f"s{i}", Kind.SERVICE, rng.choice([0.05, 0.1, 0.2]),
                                FaultMode.WEAK) for i in range(n)}
    comps["bus"] = Component("bus", Kind.BUS, 0.01, FaultMode.ALL_OUTPUTS_FAIL)
    conns: dict[str, Connection] = {}
    for i in range(n):
        for k in range(rng.randint(1, 2)):
            cid = f"y{i}_{k}"
            earlier = [c for c in conns if int(c[1:].split("_")[0]) < i]
            inputs = tuple(rng.sample(earlier, min(len(earlier), rng.randint(0, 3))))
            via = "bus" if rng.random() < 0.4 else None
            conns[cid] = Connection(cid, ConnectionType.FRAME if via else ConnectionType.EVENT,
                                    f"s{i}", (), False, inputs, via=via)
    obs = {}
    for cid in conns:
        if rng.random() < 0.6:
            obs[f"o_{cid}"] = Observer(f"o_{cid}", ObserverType.PERIODIC_EVENT, connection=cid,
                                       params=MappingProxyType({"max_gap_ms": 10}))
    for i in range(n):
        if rng.random() < 0.3:
            obs[f"a{i}"] = Observer(f"a{i}", ObserverType.ALIVE, component=f"s{i}")
    return Model("random", comps, conns, obs)


@pytest.mark.parametrize("seed", range(60))
def test_kernel_agrees_with_brute_force(seed):
    from candiag.simulate import observations

    rng = random.Random(seed)
    model = random_model(rng, rng.randint(3, 7))
    faulty = rng.sample(sorted(model.components), rng.randint(1, 2))
    obs = observations(model, set(faulty))
    if seed % 3 == 0:  # some observers unknown
        obs = {o: s for o, s in obs.items() if rng.random() < 0.7}
    result = Kernel(model).diagnose(obs)
    expected = brute_force(model, obs)
    if result.unexplained:
        assert expected == []
        return
    listed = result.diagnoses(None)
    got = sorted(d.components for d in listed)
    assert got == sorted(expected)
    assert result.first() == listed[0]  # the eager best is the stream's first
    assert result.count == len(expected)


# -- fault modes (GDE+): a bus is dead or degraded -------------------------------
WATCHED_HUB = HUB + "  bs: {type: bus_state, bus: can0, max_error_rate: 20}\n"


def test_a_degraded_bus_is_found_from_its_bus_state_while_frames_flow():
    kernel = Kernel(model_of(WATCHED_HUB))
    result = kernel.diagnose({"hb1": "ok", "hb2": "ok", "bs": "violated"})
    assert [(d.components, d.modes) for d in result.diagnoses()] == [(("can0",), ("degraded",))]
    assert result.first().modes == ("degraded",) and result.mode_of("can0") == "degraded"
    assert result.exonerated == () and result.unexplained == ()
    # the old single mode: flowing frames exonerate the bus, the bus state is unexplained
    old = Kernel(model_of(WATCHED_HUB.replace("channel: hub}", "channel: hub, fault_mode: all_outputs_fail}")))
    result = old.diagnose({"hb1": "ok", "hb2": "ok", "bs": "violated"})
    assert result.unexplained == ("bs",) and result.exonerated == ("can0",)


def test_a_silent_node_is_the_one_diagnosis_while_the_bus_state_is_not_violated():
    kernel = Kernel(model_of(WATCHED_HUB))
    for bus_state in ("ok", "unknown"):
        result = kernel.diagnose({"hb1": "violated", "hb2": "ok", "bs": bus_state})
        assert [(d.components, d.modes) for d in result.diagnoses()] == [(("n1",), ("abnormal",))]
        assert result.exonerated == ("can0",)
    # with errors on the bus, the degraded bus explains the lost heartbeat too
    result = kernel.diagnose({"hb1": "violated", "hb2": "ok", "bs": "violated"})
    assert [(d.components, d.modes) for d in result.diagnoses()] == [(("can0",), ("degraded",))]


def test_a_bus_whose_frames_all_stopped_is_dead():
    kernel = Kernel(model_of(WATCHED_HUB))
    for bus_state in ("ok", "violated"):  # silent_ms or bus-off violate it too
        result = kernel.diagnose({"hb1": "violated", "hb2": "violated", "bs": bus_state})
        assert [(d.components, d.modes) for d in result.diagnoses()] == [(("can0",), ("dead",))]


def test_the_modes_left_by_the_observations_rank_the_component():
    kernel = Kernel(model_of(HUB.replace("channel: hub}", """channel: hub,
        modes: {dead: {prior: 0.3, outputs: fail}, flaky: {prior: 0.001}}}""")))
    # nothing refutes dead (0.3): the bus before the node (0.02)
    result = kernel.diagnose({"hb1": "violated"})
    assert [(d.components, d.modes) for d in result.diagnoses()] == [
        (("can0",), ("dead",)), (("n1",), ("abnormal",))]
    # n2's heartbeat refutes dead: the bus only as flaky (0.001), after the node
    result = kernel.diagnose({"hb1": "violated", "hb2": "ok"})
    assert [(d.components, d.modes) for d in result.diagnoses()] == [
        (("n1",), ("abnormal",)), (("can0",), ("flaky",))]
    assert result.diagnoses()[1].log_odds == pytest.approx(-6.906755)  # log(0.001 / 0.999)
    assert result.mode_overrides == {"can0": "flaky"}


def test_a_mode_seen_by_an_observer_the_model_lacks_is_never_a_candidate():
    kernel = Kernel(model_of(HUB))  # a bus without a bus-state observer: dead only, as before
    result = kernel.diagnose({"hb1": "violated", "hb2": "ok"})
    assert [d.components for d in result.diagnoses()] == [("n1",)]
    assert result.exonerated == ("can0",)
