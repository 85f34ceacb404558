"""The paper's XML model format: import into our YAML schema, export back,
and the messages for broken files, pinned word for word."""

from __future__ import annotations

import random
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from candiag.errors import ModelError
from candiag.model import ConnectionType, Kind, Model, ObserverType, load_model, parse_model
from candiag.model.xmlformat import RULES, model_to_xml, xml_to_yaml_text

MODELS = Path(__file__).resolve().parents[1] / "models"
TABLE1 = MODELS / "paper-table1.xml"


def imported(xml_text: str, source: str = "t.xml") -> Model:
    return parse_model(xml_to_yaml_text(xml_text, source), source + ".yaml")


def problems(xml_text: str, source: str = "t.xml") -> list[str]:
    with pytest.raises(ModelError) as info:
        xml_to_yaml_text(xml_text, source)
    return info.value.problems


def shape(model: Model) -> tuple:
    """What the round trip keeps: components (id, kind), connections
    (type, producer, consumers, strong) and observers (type, target, params;
    their ids are generated)."""
    components = {c.id: c.kind for c in model.components.values()}
    connections = {c.id: (c.type, c.producer, c.consumers, c.strong)
                   for c in model.connections.values()}
    observers = sorted((o.type.value, o.connection or "", o.component or "", o.extra,
                        tuple(sorted(o.params.items()))) for o in model.observers.values())
    return components, connections, observers


def round_trip(model: Model) -> Model:
    return imported(model_to_xml(model), "exported.xml")


# -- the paper's Table 1 -------------------------------------------------------
def test_shipped_table1_imports_and_loads():
    model = imported(TABLE1.read_text(encoding="utf-8"), str(TABLE1))
    assert model.name == "paper-table1"
    assert {c.id: c.kind for c in model.components.values()} == {
        "MotionService": Kind.SERVICE, "CanService": Kind.SERVICE}
    assert all(c.params["backend"] == "observe" and not c.restartable
               for c in model.components.values())
    (threads,) = [o for o in model.observers.values() if o.type is ObserverType.THREADS]
    assert (threads.component, threads.params["min"]) == ("MotionService", 6)
    assert model.strong_dependencies("MotionService") == ["CanService"]
    assert model.strong_dependents("CanService") == ["MotionService"]
    (periodic,) = [o for o in model.observers.values() if o.type is ObserverType.PERIODIC_EVENT]
    assert periodic.connection == "MotionDelta"
    assert periodic.params["max_gap_ms"] == 150
    delta = model.connections["MotionDelta"]
    assert (delta.type, delta.producer, delta.strong) == (ConnectionType.EVENT, "MotionService", False)


def test_shipped_table1_holds_the_table_as_printed():
    root = ET.parse(TABLE1).getroot()
    (motion,) = [c for c in root if c.get("id") == "MotionService"]
    rules = [(r.get("class"), [(p.get("name"), p.text) for p in r]) for r in motion]
    assert rules == [
        ("SPAWNS-PROCESS-RULE", [("min-process-count", "6")]),
        ("DIRECT-DEPENDENCY-RULE", [("component-id", "CanService")]),
        ("PERIODIC-EVENT-PRODUCTION-RULE", [("max-sleep-time", "150"), ("event-name", "MotionDelta")]),
    ]


def test_yaml_text_is_readable_and_says_where_it_came_from():
    text = xml_to_yaml_text(TABLE1.read_text(encoding="utf-8"), "models/paper-table1.xml")
    assert text == textwrap.dedent("""\
        # Imported by candiag from models/paper-table1.xml, a model in the XML format of
        # Steinbauer et al. (section 4, Table 1). Every service is observe-only, as
        # the XML gives no command: add `run: [argv...]` to let candiag restart it.
        name: paper-table1

        services:
          MotionService: {backend: observe}
          CanService:    {backend: observe}

        connections:
          CanService_MotionService: {type: call, from: CanService, to: [MotionService]}   # strong dependency
          MotionDelta:              {type: event, from: MotionService}

        observers:
          MotionService_threads: {type: threads, service: MotionService, min: 6}
          MotionDelta_periodic:  {type: periodic_event, event: MotionDelta, max_gap_ms: 150}
        """)


def test_bare_component_root_and_referenced_components_become_services():
    model = imported(TABLE1.read_text(encoding="utf-8").split("<model", 1)[0] + textwrap.dedent("""\
        <component id="MotionService">
          <rule class="DIRECT-DEPENDENCY-RULE">
            <property name="component-id">CanService</property>
          </rule>
        </component>
        """), "motion.xml")
    assert model.name == "motion"
    assert list(model.components) == ["MotionService", "CanService"]
    assert model.components["CanService"].params["backend"] == "observe"


# -- all rule classes, the round trip ------------------------------------------------
RICH = """\
<model name="rich">
  <component id="WorldModel">
    <rule class="CONDITIONAL-EVENT-PRODUCTION-RULE">
      <property name="event-name">WorldState</property>
      <property name="trigger-event-name">ObjectMeasurement</property>
      <property name="max-delay-time">200</property>
    </rule>
    <rule class="EVENT-DEPENDENCY-RULE">
      <property name="event-name">MotionDelta</property>
    </rule>
  </component>
  <component id="Vision">
    <rule class="PERIODIC-EVENT-PRODUCTION-RULE">
      <property name="max-sleep-time">0.5</property>
      <property name="event-name">ObjectMeasurement</property>
    </rule>
    <rule class="EVENT-PRODUCTION-RULE">
      <property name="event-name">yes</property>
    </rule>
  </component>
  <component id="Motion">
    <rule class="SPAWNS-PROCESS-RULE"><property name="min-process-count">6</property></rule>
    <rule class="DIRECT-DEPENDENCY-RULE"><property name="component-id">CAN</property></rule>
    <rule class="PERIODIC-METHOD-CALL-RULE">
      <property name="method-name">CAN_2</property>
      <property name="component-id">CAN</property>
      <property name="max-sleep-time">200</property>
    </rule>
    <rule class="PERIODIC-EVENT-PRODUCTION-RULE">
      <property name="max-sleep-time">150</property>
      <property name="event-name">MotionDelta</property>
    </rule>
  </component>
  <component id="Behavior Engine &amp; co: 1">
    <rule class="PERIODIC-METHOD-CALL-RULE">
      <property name="method-name">RangeSensor</property>
      <property name="component-id">Sonar</property>
      <property name="max-sleep-time">300</property>
      <property name="max-response-time">100</property>
    </rule>
    <rule class="DIRECT-DEPENDENCY-RULE"><property name="component-id">Motion</property></rule>
    <rule class="EVENT-DEPENDENCY-RULE"><property name="event-name">yes</property></rule>
    <rule class="EVENT-DEPENDENCY-RULE"><property name="event-name">MotionDelta</property></rule>
    <rule class="EVENT-DEPENDENCY-RULE"><property name="event-name">WorldState</property></rule>
  </component>
  <component id="Sonar">
    <rule class="PERIODIC-METHOD-CALL-RULE">
      <property name="method-name">CAN_1</property>
      <property name="component-id">CAN</property>
      <property name="max-sleep-time">300</property>
    </rule>
  </component>
</model>
"""


def test_every_rule_class_maps_onto_the_model():
    model = imported(RICH)
    be = "Behavior Engine & co: 1"
    assert list(model.components) == ["WorldModel", "Vision", "Motion", be, "Sonar", "CAN"]
    conn = model.connections
    assert (conn["WorldState"].producer, conn["WorldState"].consumers) == ("WorldModel", (be,))
    # the conditional production consumes its trigger
    assert conn["ObjectMeasurement"].consumers == ("WorldModel",)
    assert conn["MotionDelta"].consumers == ("WorldModel", be)
    assert (conn["yes"].type, conn["yes"].producer, conn["yes"].consumers) == (
        ConnectionType.EVENT, "Vision", (be,))
    assert (conn["CAN_Motion"].type, conn["CAN_Motion"].strong) == (ConnectionType.CALL, True)
    assert model.strong_dependencies(be) == ["Motion", "Sonar"]
    assert model.strong_dependencies("Motion") == ["CAN"]
    assert model.weak_dependencies(be) == ["Vision", "WorldModel"]
    obs = {o.id: o for o in model.observers.values()}
    assert obs["WorldState_after_ObjectMeasurement"].params["after"] == "ObjectMeasurement"
    assert obs["WorldState_after_ObjectMeasurement"].params["within_ms"] == 200
    assert obs["ObjectMeasurement_periodic"].params["max_gap_ms"] == 0.5
    calls = obs[f"RangeSensor_{be}_calls"]
    assert (calls.type, calls.connection, calls.extra) == (ObserverType.PERIODIC_CALL, "RangeSensor", (be,))
    assert (calls.params["max_gap_ms"], calls.params["answer_within_ms"]) == (300, 100)
    assert obs["CAN_2_Motion_calls"].params["answer_within_ms"] is None


@pytest.mark.parametrize("xml_text", [TABLE1.read_text(encoding="utf-8"), RICH], ids=["table1", "rich"])
def test_round_trip(xml_text):
    model = imported(xml_text)
    again = round_trip(model)
    assert shape(again) == shape(model)
    assert model_to_xml(again) == model_to_xml(model).replace("t.xml.yaml", "exported.xml.yaml")


def _random_xml(rng: random.Random) -> str:
    root = ET.Element("model", name=f"random{rng.randrange(1000)}")
    count = rng.randrange(1, 8)
    events: list[str] = []

    def rule(parent: ET.Element, cls: str, **props: object) -> None:
        element = ET.SubElement(parent, "rule", {"class": cls})
        for name, value in props.items():
            ET.SubElement(element, "property", name=name.replace("_", "-")).text = str(value)

    components = [ET.SubElement(root, "component", id=f"S{i}") for i in range(count)]
    plan = []
    for i, component in enumerate(components):
        for n in range(rng.randrange(3)):
            events.append(f"E{i}_{n}")
            plan.append((component, i, f"E{i}_{n}"))
    for component, i, event in plan:
        choice = rng.randrange(3)
        if choice == 0:
            rule(component, "PERIODIC-EVENT-PRODUCTION-RULE", max_sleep_time=rng.choice([50, 150, 0.25]),
                 event_name=event)
        elif choice == 1:
            rule(component, "CONDITIONAL-EVENT-PRODUCTION-RULE", event_name=event,
                 trigger_event_name=rng.choice(events), max_delay_time=rng.randrange(10, 500))
        else:
            rule(component, "EVENT-PRODUCTION-RULE", event_name=event)
    for i, component in enumerate(components):
        if rng.random() < 0.5:
            rule(component, "SPAWNS-PROCESS-RULE", min_process_count=rng.randrange(1, 9))
        for j in range(i):  # servers come first: no cycle of strong dependencies
            pick = rng.randrange(4)
            if pick == 1:
                rule(component, "DIRECT-DEPENDENCY-RULE", component_id=f"S{j}")
            elif pick == 2:
                rule(component, "PERIODIC-METHOD-CALL-RULE", method_name=f"m{j}_{rng.randrange(2)}",
                     component_id=f"S{j}", max_sleep_time=rng.randrange(50, 400))
        for event in rng.sample(events, min(len(events), rng.randrange(3))):
            if not event.startswith(f"E{i}_"):
                rule(component, "EVENT-DEPENDENCY-RULE", event_name=event)
    return ET.tostring(root, encoding="unicode")


@pytest.mark.parametrize("seed", range(40))
def test_round_trip_of_generated_models(seed):
    model = imported(_random_xml(random.Random(seed)))
    assert shape(round_trip(model)) == shape(model)


def test_export_of_the_robot_keeps_the_software_level(robot):
    xml_text = model_to_xml(robot)
    assert xml_text.splitlines()[1] == (
        "<!-- exported by candiag from " + robot.source + "; left out, as the format cannot say "
        "them: 1 broker, 1 bus, 2 CANopen nodes, 6 frame connections, 9 alive observers, "
        "1 bus_state observer, 1 conditional_frame observer, 2 emcy observers, "
        "2 heartbeat observers, 3 periodic_frame observers, 2 progress observers -->")
    model = imported(xml_text)
    services = [c.id for c in robot.components.values() if c.kind is Kind.SERVICE]
    assert list(model.components) == services
    for sid in services:
        assert model.strong_dependencies(sid) == robot.strong_dependencies(sid), sid
        assert model.strong_dependents(sid) == robot.strong_dependents(sid), sid
    software = {o.type for o in robot.observers.values()} & {
        ObserverType.THREADS, ObserverType.PERIODIC_EVENT, ObserverType.CONDITIONAL_EVENT,
        ObserverType.PERIODIC_CALL}
    kept = [o for o in robot.observers.values() if o.type in software]
    assert len(model.observers) == len(kept) == 12
    assert shape(round_trip(model)) == shape(model)


def test_export_writes_an_unwatched_event_so_its_consumers_keep_it():
    model = imported(RICH)
    assert ('<rule class="EVENT-PRODUCTION-RULE">\n      <property name="event-name">yes</property>'
            in model_to_xml(model))


def test_rule_classes_are_the_papers_plus_one():
    assert list(RULES) == [
        "SPAWNS-PROCESS-RULE", "DIRECT-DEPENDENCY-RULE", "PERIODIC-EVENT-PRODUCTION-RULE",
        "CONDITIONAL-EVENT-PRODUCTION-RULE", "PERIODIC-METHOD-CALL-RULE", "EVENT-DEPENDENCY-RULE",
        "EVENT-PRODUCTION-RULE"]


# -- problems, word for word ---------------------------------------------------------
def test_malformed_xml_names_file_line_and_column():
    text = '<model name="m">\n  <component id="A">\n    <rule class="SPAWNS-PROCESS-RULE">\n  </component>\n'
    assert problems(text, "m.xml") == [
        "m.xml:4:5: document: expected well-formed XML, got mismatched tag"]
    assert problems("", "empty.xml") == [
        "empty.xml:1:1: document: expected well-formed XML, got no element found"]


def test_unknown_rule_class():
    text = textwrap.dedent("""\
        <model name="m">
          <component id="MotionService">
            <rule class="SPAWNS-THREAD-RULE">
              <property name="min-process-count">6</property>
            </rule>
          </component>
        </model>
        """)
    assert problems(text, "m.xml") == [
        "m.xml:3:5: model.component[MotionService].rule[1].class: expected one of "
        "SPAWNS-PROCESS-RULE, DIRECT-DEPENDENCY-RULE, PERIODIC-EVENT-PRODUCTION-RULE, "
        "CONDITIONAL-EVENT-PRODUCTION-RULE, PERIODIC-METHOD-CALL-RULE, EVENT-DEPENDENCY-RULE, "
        "EVENT-PRODUCTION-RULE, got 'SPAWNS-THREAD-RULE'"]


def test_every_problem_of_the_elements_at_once():
    text = textwrap.dedent("""\
        <model name="m">
          <component id="A">
            <rule class="SPAWNS-PROCESS-RULE">
              <property name="min-process-count">six</property>
              <property name="max">1</property>
            </rule>
            <rule class="PERIODIC-EVENT-PRODUCTION-RULE">
              <property name="event-name">E</property>
              <property name="event-name">F</property>
            </rule>
            <rule/>
            <note/>
          </component>
          <component/>
          <component id="A"/>
          <thing/>
        </model>
        """)
    assert problems(text, "m.xml") == [
        "m.xml:4:7: model.component[A].rule[1].property[min-process-count]: expected an integer >= 1, got 'six'",
        "m.xml:5:7: model.component[A].rule[1].property[max]: expected a <property> of "
        "SPAWNS-PROCESS-RULE named one of min-process-count, got 'max'",
        "m.xml:7:5: model.component[A].rule[2].property[max-sleep-time]: expected a time in ms > 0, got nothing",
        "m.xml:9:7: model.component[A].rule[2].property[event-name]: expected each property once, "
        "got 'event-name' again (first at line 8)",
        "m.xml:11:5: model.component[A].rule[3].class: expected one of SPAWNS-PROCESS-RULE, "
        "DIRECT-DEPENDENCY-RULE, PERIODIC-EVENT-PRODUCTION-RULE, CONDITIONAL-EVENT-PRODUCTION-RULE, "
        "PERIODIC-METHOD-CALL-RULE, EVENT-DEPENDENCY-RULE, EVENT-PRODUCTION-RULE, got nothing",
        "m.xml:12:5: model.component[A].rule[4]: expected a <rule> element, got 'note'",
        "m.xml:14:3: model.component[2].id: expected a component id, got nothing",
        "m.xml:15:3: model.component[A].id: expected a component id used once, got 'A', already defined at line 2",
        "m.xml:16:3: model.thing: expected a <component> element, got 'thing'",
    ]


def test_every_problem_of_the_references_at_once():
    text = textwrap.dedent("""\
        <model>
          <component id="A">
            <rule class="EVENT-DEPENDENCY-RULE"><property name="event-name">Nope</property></rule>
            <rule class="DIRECT-DEPENDENCY-RULE"><property name="component-id">B</property></rule>
            <rule class="DIRECT-DEPENDENCY-RULE"><property name="component-id">A</property></rule>
            <rule class="PERIODIC-METHOD-CALL-RULE">
              <property name="method-name">E</property>
              <property name="component-id">C</property>
              <property name="max-sleep-time">10</property>
            </rule>
          </component>
          <component id="B">
            <rule class="DIRECT-DEPENDENCY-RULE"><property name="component-id">A</property></rule>
            <rule class="PERIODIC-EVENT-PRODUCTION-RULE">
              <property name="event-name">E</property>
              <property name="max-sleep-time">5</property>
            </rule>
            <rule class="EVENT-DEPENDENCY-RULE"><property name="event-name">E</property></rule>
          </component>
          <component id="C">
            <rule class="EVENT-PRODUCTION-RULE"><property name="event-name">E</property></rule>
          </component>
        </model>
        """)
    assert problems(text, "r.xml") == [
        "r.xml:3:41: model.component[A].rule[1].property[event-name]: expected an event that a "
        "component produces (E), got 'Nope'",
        "r.xml:4:42: model.component[A].rule[2].property[component-id]: expected no cycle of "
        "strong dependencies, got A -> B -> A",
        "r.xml:5:42: model.component[A].rule[3].property[component-id]: expected a component "
        "other than A itself, got 'A'",
        "r.xml:7:7: model.component[A].rule[4].property[method-name]: expected a name not used by "
        "an event (PERIODIC-EVENT-PRODUCTION-RULE at line 14), got 'E'",
        "r.xml:18:41: model.component[B].rule[3].property[event-name]: expected an event of "
        "another component, got 'E', produced by B itself",
        "r.xml:21:41: model.component[C].rule[1].property[event-name]: expected an event produced "
        "by one component (E is produced by B, line 14), got 'C'",
    ]


def test_entity_declarations_are_refused():
    assert problems('<!DOCTYPE m [<!ENTITY a "aaaa">]>\n<model/>', "e.xml") == [
        "e.xml:1:25: document: expected XML without entity declarations, got <!ENTITY a>"]


def test_shipped_file_loads_through_a_file_too(tmp_path):
    target = tmp_path / "paper-table1.yaml"
    target.write_text(xml_to_yaml_text(TABLE1.read_text(encoding="utf-8"), str(TABLE1)),
                      encoding="utf-8")
    assert load_model(target).name == "paper-table1"
