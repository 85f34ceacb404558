"""The YAML loader: every problem at once, each with its position, messages
pinned word for word."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from candiag.errors import ModelError
from candiag.model import ConnectionType, Kind, NMTState, ObserverType, load_model, parse_model
from candiag.model.types import FaultMode

HERE = Path(__file__).parent

BROKEN_EXPECTED = """\
X:2:1: colour: expected one of the keys name, settle_ms, defaults, buses, brokers, services, nodes, can_nodes, connections, observers, got 'colour'
X:4:51: buses.can0.bitrate: expected a bitrate in bit/s in 1..8000000, got 'fast'
X:8:36: services.A.prior: expected a probability in (0, 1), got 2
X:9:12: services.B.run: expected a command as a list of strings (argv, no shell), got 'python3 b.py'
X:10:6: services.C.unit: expected a systemd unit name for backend systemd, got nothing
X:11:3: services.A: expected a component id used once, got 'A', already defined at line 8
X:13:20: nodes.drive.node_id: expected a node id in 1..127, got 200
X:14:28: nodes.sonar.bus: expected one of the known buses (can0), got 'can1'
X:15:3: nodes.arm.heartbeat_ms: expected a heartbeat period in ms > 0 (observer o9 consumes it), got 0
X:16:3: nodes.arm2.node_id: expected a node id not used by another node on bus can0, got 4, already used by arm
X:18:3: connections.x1: expected no cycle of strong dependencies, got A -> B -> A
X:20:27: connections.x3.from: expected one of the known components (A, B, C, arm, arm2, can0, drive, mqtt, sonar), got 'Z'
X:20:38: connections.x3.to: expected one of the known components (A, B, C, arm, arm2, can0, drive, mqtt, sonar), got 'Q'
X:21:3: connections.x4.cob_id: expected a frame produced by arm (0x184 is the TPDO1 of node_id 4), got one from A
X:22:3: connections.x5.cob_id: expected a COB-ID that arm transmits (0x204 is its own RPDO1), got 0x204 from arm
X:23:7: connections.x6.bus: expected the bus the frame travels on (A is on none), got nothing
X:23:38: connections.x6.cob_id: expected a standard CAN id (0..0x7FF; set extended: true for 29-bit ids), got 0x900
X:24:14: connections.x7.type: expected one of call, resource, event, frame, got 'telepathy'
X:25:48: connections.x8.inputs: expected a connection that A consumes (x2, x5), got 'x9'
X:27:37: observers.o1.event: expected a connection of type event, got call 'x1'
X:28:37: observers.o2.event: expected one of the known event connections (x8), got 'nope'
X:28:55: observers.o2.max_gap_ms: expected a time in ms > 0, got -5
X:29:50: observers.o3.consumer_ms: expected a consumer time above the producer time (50 ms of arm2), got 40
X:30:32: observers.o4.service: expected a service, got canopen_node 'drive'
X:30:44: observers.o4.min: expected an integer >= 1, got 0
X:31:47: observers.o5.client: expected a consumer of x1 (B), got 'A'
X:32:14: observers.o6.type: expected one of periodic_event, conditional_event, periodic_call, threads, periodic_frame, conditional_frame, heartbeat, emcy, bus_state, alive, progress, memory, signal_range, signal_change, message_counter, node_guard, got 'bogus'
X:33:33: observers.o7.extra_key: expected one of the keys type, description, service, got 'extra_key'
X:34:69: observers.o8.min_gap_ms: expected a time below max_gap_ms (10), got 20"""


def problems(text: str) -> list[str]:
    with pytest.raises(ModelError) as info:
        parse_model(textwrap.dedent(text), "m.yaml")
    return info.value.problems


def test_every_problem_at_once_with_positions():
    path = HERE / "models" / "broken.yaml"
    with pytest.raises(ModelError) as info:
        load_model(path)
    got = [line.replace(str(path), "X", 1) for line in info.value.problems]
    assert got == BROKEN_EXPECTED.splitlines()


def test_yaml_syntax_error_names_file_line_and_column():
    assert problems("a: [1,\n") == [
        "m.yaml:2:1: document: expected valid YAML, got expected the node content, but found '<stream end>'"]


def test_unreadable_file(tmp_path):
    with pytest.raises(ModelError) as info:
        load_model(tmp_path / "missing.yaml")
    assert info.value.problems == [
        f"{tmp_path / 'missing.yaml'}: expected a readable model file, got No such file or directory"]


def test_document_must_be_a_mapping():
    assert problems("- a\n- b\n") == [
        "m.yaml:1:1: document: expected a mapping of model sections, got a list"]


def test_duplicate_ids_across_kinds_and_within_sections():
    got = problems("""\
        buses:
          X: {interface: virtual, channel: c}
        services:
          X: {run: [a]}
        connections:
          e: {type: event, from: X, to: []}
          e: {type: event, from: X}
        observers:
          o: {type: alive, service: X}
          o: {type: alive, service: X}
        """)
    assert got == [
        "m.yaml:4:3: services.X: expected a component id used once, got 'X', already defined at line 2",
        "m.yaml:7:3: connections.e: expected a connection id used once, got 'e', already defined at line 6",
        # no "observers.o.service: expected a service, got bus 'X'": the service X is reported above
        "m.yaml:10:3: observers.o: expected an observer id used once, got 'o', already defined at line 9",
    ]


def test_node_id_twice_on_one_bus_but_fine_on_two_buses():
    base = """\
        buses:
          a: {interface: virtual, channel: a}
          b: {interface: virtual, channel: b}
        nodes:
          n1: {node_id: 5, bus: a}
          n2: {node_id: 5, bus: %s}
        """
    parse_model(textwrap.dedent(base % "b"), "m.yaml")
    assert problems(base % "a") == [
        "m.yaml:6:3: nodes.n2.node_id: expected a node id not used by another node on bus a, got 5, already used by n1"]


def test_heartbeat_consumer_time_must_exceed_producer_time():
    text = """\
        buses: {can0: {interface: virtual, channel: c}}
        nodes: {drive: {node_id: 2, bus: can0, heartbeat_ms: 100}}
        observers:
          hb: {type: heartbeat, node: drive, consumer_ms: %s}
        """
    assert problems(text % 100) == [
        "m.yaml:4:51: observers.hb.consumer_ms: expected a consumer time above the producer time (100 ms of drive), got 100"]
    model = parse_model(textwrap.dedent(text % 250), "m.yaml")
    assert model.observers["hb"].params["consumer_ms"] == 250


def test_heartbeat_defaults_three_times_producer_and_operational():
    model = parse_model(textwrap.dedent("""\
        buses: {can0: {interface: virtual, channel: c}}
        nodes: {drive: {node_id: 2, bus: can0, heartbeat_ms: 100}}
        observers: {hb: {type: heartbeat, node: drive}}
        """))
    hb = model.observers["hb"]
    assert hb.params["consumer_ms"] == 300
    assert hb.params["states"] == (NMTState.OPERATIONAL,)
    conn = model.connections[hb.connection]
    assert (conn.producer, conn.via, conn.cob_id, conn.inputs) == ("drive", "can0", 0x702, ())


def test_cob_id_object_names_resolve_per_node():
    model = parse_model(textwrap.dedent("""\
        buses: {can0: {interface: virtual, channel: c}}
        nodes: {drive: {node_id: 2, bus: can0}}
        services: {CAN: {run: [x]}}
        connections:
          t: {type: frame, from: drive, to: [CAN], cob_id: tpdo2}
          r: {type: frame, from: CAN, to: [drive], bus: can0, cob_id: drive.rpdo1}
          sdo: {type: frame, from: CAN, to: [drive], bus: can0, cob_id: drive.sdo_rx}
        """))
    assert model.connections["t"].cob_id == 0x282
    assert model.connections["t"].via == "can0"  # a node's frames default to its bus
    assert model.connections["r"].cob_id == 0x202
    assert model.connections["sdo"].cob_id == 0x602


def test_extended_ids_need_the_flag():
    text = """\
        buses: {can0: {interface: virtual, channel: c}}
        can_nodes: {lidar: {bus: can0}}
        connections:
          f: {type: frame, from: lidar, cob_id: 0x18FF0010%s}
        """
    assert problems(text % "") == [
        "m.yaml:4:41: connections.f.cob_id: expected a standard CAN id (0..0x7FF; set extended: true for 29-bit ids), got 0x18FF0010"]
    model = parse_model(textwrap.dedent(text % ", extended: true"))
    assert model.connections["f"].extended and model.connections["f"].cob_id == 0x18FF0010


def test_frames_travel_on_buses_and_events_via_brokers():
    got = problems("""\
        buses: {can0: {interface: virtual, channel: c}}
        brokers: {mqtt: {}}
        services: {A: {run: [a]}, B: {run: [b]}}
        connections:
          e: {type: event, from: A, to: [B], via: can0}
          f: {type: frame, from: A, to: [B], bus: mqtt, cob_id: 0x123}
        """)
    assert got == [
        "m.yaml:5:43: connections.e.via: expected a broker, got bus 'can0'",
        "m.yaml:6:43: connections.f.bus: expected a bus, got broker 'mqtt'",
    ]


def test_defaults_and_kinds(robot):
    assert robot.components["can0"].kind is Kind.BUS
    assert robot.components["can0"].fault_mode is FaultMode.ALL_OUTPUTS_FAIL
    assert robot.components["mqtt"].fault_mode is FaultMode.ALL_OUTPUTS_FAIL
    assert robot.components["Motion"].fault_mode is FaultMode.WEAK
    assert robot.components["Motion"].repair.stop_delays_s == (0.5, 0.5)
    assert robot.components["Motion"].params["run"][-1] == "motion"
    assert robot.connections["CAN_2"].type is ConnectionType.CALL and robot.connections["CAN_2"].strong
    assert not robot.connections["MotionDelta"].strong
    # default inputs: everything the producer consumes; narrowed where given
    assert robot.connections["WorldState"].inputs == ("MotionDelta", "ObjectMeasurement")
    assert robot.connections["CAN_2"].inputs == ("drive.tpdo1",)
    assert robot.observers["motion_threads"].type is ObserverType.THREADS
    assert robot.observers["motion_threads"].params["min"] == 6
    assert robot.observers["range_sensor_calls"].extra == ("BehaviorEngine",)


def test_repair_settings_and_priors():
    model = parse_model(textwrap.dedent("""\
        defaults:
          priors: {service: 0.2}
          repair: {stop_delays_s: [1, 2], rate_limit: {burst: 5, interval_s: 60}}
        services:
          A: {run: [a]}
          B: {run: [b], prior: 0.5, repair: {safe_state: [stop-motors, --now]}}
          C: {match: c-daemon}
        """))
    a, b, c = (model.components[x] for x in "ABC")
    assert a.prior == 0.2 and b.prior == 0.5
    assert a.repair.stop_delays_s == (1.0, 2.0) and b.repair.stop_delays_s == (1.0, 2.0)
    assert b.repair.rate_limit.burst == 5 and b.repair.safe_state == ("stop-motors", "--now")
    assert c.params["backend"] == "observe" and not c.restartable


def test_safe_state_must_be_an_argv_list():
    got = problems("""\
        services:
          A: {run: [a], repair: {safe_state: "stop-motors --now"}}
        """)
    assert got == ["m.yaml:2:38: services.A.repair.safe_state: expected a command as a list of strings "
                   "(argv, no shell), got 'stop-motors --now'"]


def test_yaml_is_loaded_safely():
    got = problems("name: !!python/object/apply:os.system ['true']\n")
    assert len(got) == 1 and "expected valid YAML" in got[0]


def test_shipped_models_load():
    for path in sorted((HERE.parent / "models").glob("*.yaml")):
        load_model(path)


def test_consumer_twice_and_broker_without_command():
    got = problems("""\
        brokers: {mqtt: {backend: process}}
        services: {A: {run: [a]}, B: {run: [b]}}
        connections:
          e: {type: event, from: A, to: [B, B]}
        """)
    assert got == [
        "m.yaml:1:17: brokers.mqtt.run: expected a command as a list of strings (argv, no shell) "
        "for backend process, got nothing",
        "m.yaml:4:33: connections.e.to: expected each consumer once, got 'B' more than once",
    ]


MATCH_MODEL = """\
    brokers: {mqtt: {host: 127.0.0.1, port: 1883}}
    services: {Motion: {run: [m]}, WM: {run: [w]}}
    connections:
      MotionDelta: {type: event, from: Motion, to: [WM], via: mqtt, topic: t/md}
    observers:
      md: {type: periodic_event, event: MotionDelta, max_gap_ms: 150, %s}
    """


def test_an_event_observer_may_state_what_a_valid_payload_holds():
    model = parse_model(textwrap.dedent(MATCH_MODEL % "match: {source: Motion, v: 1}"), "m.yaml")
    assert model.observers["md"].params["match"] == {"source": "Motion", "v": 1}
    model = parse_model(textwrap.dedent(MATCH_MODEL % "match: [seq]"), "m.yaml")
    assert model.observers["md"].params["match"] == ("seq",)


@pytest.mark.parametrize("match, got", [
    ("match: source", "'source'"),
    ("match: {}", "a mapping"),
    ("match: {source: [Motion]}", "a mapping"),
    ("match: [1]", "a list"),
])
def test_a_bad_match_is_refused_with_its_position(match, got):
    assert problems(MATCH_MODEL % match) == [
        f"m.yaml:6:74: observers.md.match: expected a mapping of JSON fields to the values they "
        f"must have, or a list of the fields that must be there, got {got}"]


# -- hostile and malformed files: bounded, positioned, never a traceback ------

def _bomb(levels: int) -> str:
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    for i in range(1, levels + 1):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def test_alias_bomb_is_refused_before_it_expands():
    assert problems(_bomb(6)) == [
        "m.yaml:5:5: document: expected at most 50000 values once aliases are expanded, got more"]
    assert all(": expected one of the keys" in line for line in problems(_bomb(2)))  # 81 values


def test_too_many_values_stop_the_composer():
    assert problems("a: [" + ", ".join(["1"] * 60_000) + "]\n") == [
        "m.yaml:1:149996: document: expected at most 50000 values, got more"]  # the 50001st


def test_too_many_aliases():
    text = "a: &a x\nb: [" + ", ".join(["*a"] * 1001) + "]\n"
    got = problems(text)
    assert got == ["m.yaml:2:" + str(5 + 4 * 1000) + ": document: expected at most 1000 aliases, got more"]


def test_recursive_alias_is_refused():
    assert problems("a: &a [*a]\n") == [
        "m.yaml:1:4: document: expected no alias inside its own anchor's value, got a recursive alias"]
    assert problems("b: &b {<<: *b}\n") == [
        "m.yaml:1:4: document: expected no alias inside its own anchor's value, got a recursive alias"]


def test_deep_nesting_is_refused_where_it_passes_the_bound():
    assert problems("a: " + "[" * 5000 + "]" * 5000 + "\n") == [
        "m.yaml:1:35: document: expected at most 32 levels of mappings and lists, got more"]


def test_aliases_cannot_stack_nesting_past_the_bound():
    lines = ["a0: &a0 " + "[" * 20 + "]" * 20]
    lines += [f"a{i}: &a{i} " + "[" * 20 + f"*a{i - 1}" + "]" * 20 for i in range(1, 3)]
    assert problems("\n".join(lines) + "\n") == [
        "m.yaml:2:16: document: expected at most 32 levels of mappings and lists once aliases "
        "are expanded, got more"]


def test_file_not_utf8_names_the_byte(tmp_path):
    latin = tmp_path / "latin.yaml"
    latin.write_bytes("name: x\n# 20 °C at startup\n".encode("latin-1"))
    utf16 = tmp_path / "utf16.yaml"
    utf16.write_bytes("name: x\n".encode("utf-16"))
    bare16 = tmp_path / "bare16.yaml"
    bare16.write_bytes("name: x\n".encode("utf-16-le"))
    assert _file_problems(latin) == [f"{latin}:2:6: document: expected UTF-8 text, got byte 0xB0"]
    assert _file_problems(utf16) == [
        f"{utf16}:1:1: document: expected UTF-8 text, got a UTF-16 byte order mark 0xFFFE"]
    assert _file_problems(bare16) == [
        f"{bare16}:1:2: document: expected UTF-8 text without NUL bytes, got byte 0x00 (a UTF-16 file?)"]
    good = tmp_path / "bom.yaml"
    good.write_bytes("\ufeffname: x # 20 °C\n".encode("utf-8"))
    assert load_model(good).name == "x"


def test_oversized_file_is_refused_before_it_is_read(tmp_path):
    big = tmp_path / "big.yaml"
    with big.open("w") as out:
        out.write("observers:\n")
        for i in range(250_000):
            out.write(f"  o{i}: {{type: alive, service: A}}\n")
    assert _file_problems(big) == [
        f"{big}:1:1: document: expected a model file of at most 524288 bytes, got more"]


def test_huge_and_not_finite_numbers_are_rejected():
    got = problems(f"""\
        settle_ms: {"9" * 5000}
        services:
          A: {{run: [a], prior: .nan}}
          B: {{run: [b], repair: {{stop_delays_s: [.inf, 1]}}}}
        """)
    assert got == [
        "m.yaml:1:12: settle_ms: expected a time in ms > 0, got '" + "9" * 100 + "'... (5000 characters)",
        "m.yaml:3:24: services.A.prior: expected a probability in (0, 1), got nan",
        "m.yaml:4:41: services.B.repair.stop_delays_s: expected two times in s, each 0..86400 "
        "(after SIGINT, after SIGTERM), got a list",
    ]
    assert problems("settle_ms: .nan\n") == ["m.yaml:1:12: settle_ms: expected a time in ms > 0, got nan"]
    assert problems("settle_ms: 1.0e+400\n") == ["m.yaml:1:12: settle_ms: expected a time in ms > 0, got inf"]


def test_numbers_open_above_have_a_bound():
    got = problems("""\
        settle_ms: 1.0e+12
        buses: {can0: {interface: virtual, channel: c, options: {receive_own_messages: true, x: .nan}}}
        nodes:
          n: {node_id: 2, bus: can0, sdo: [{index: 0x1017, value: 70000, size: 2}, {index: 0x1018, value: .inf}]}
        services:
          A: {run: [a], repair: {rate_limit: {burst: 10000000}}}
        observers:
          t: {type: threads, service: A, min: 6}
        """)
    assert got == [
        "m.yaml:1:12: settle_ms: expected a time in ms of at most 86400000, got 1000000000000.0",
        "m.yaml:2:89: buses.can0.options.x: expected a string, a finite number, true or false, got nan",
        "m.yaml:4:59: nodes.n.sdo[0].value: expected an integer that fits in 2 bytes, a finite number "
        "or a string, got 70000",
        "m.yaml:4:99: nodes.n.sdo[1].value: expected an integer that fits in 8 bytes, a finite number "
        "or a string, got inf",
        "m.yaml:6:46: services.A.repair.rate_limit.burst: expected an integer of at most 1000000, "
        "got 10000000",
    ]


def test_scalars_that_only_look_typed_are_judged_as_text():
    got = problems("""\
        name: 2020-13-45
        settle_ms: !!int ""
        """)
    assert got == ['m.yaml:2:12: settle_ms: expected a time in ms > 0, got \'\'']


def _file_problems(path: Path) -> list[str]:
    with pytest.raises(ModelError) as info:
        load_model(path)
    return info.value.problems


def test_commands_with_nul_or_empty_items_are_refused():
    got = problems("""\
        defaults: {repair: {safe_state: [/bin/true, ""]}}
        services:
          A: {run: ["a\\0b"], env: {X: "1\\0"}}
          B: {run: [b], cwd: "/tmp\\0x"}
          C: {run: []}
        """)
    assert got == [
        "m.yaml:1:45: defaults.repair.safe_state[1]: expected a non-empty string without NUL bytes, got ''",
        "m.yaml:3:13: services.A.run[0]: expected a non-empty string without NUL bytes, got 'a\\x00b'",
        "m.yaml:3:27: services.A.env: expected a mapping of variable names to strings, got a mapping",
        "m.yaml:4:22: services.B.cwd: expected a string without NUL bytes, got '/tmp\\x00x'",
        "m.yaml:5:12: services.C.run: expected a command as a list of strings (argv, no shell), not an "
        "empty one, got a list",
    ]


def test_a_program_not_found_is_a_warning(tmp_path):
    tool = tmp_path / "bin" / "motiond"
    tool.parent.mkdir()
    tool.write_text("#!/bin/sh\n")
    tool.chmod(0o755)
    model = parse_model(textwrap.dedent(f"""\
        defaults: {{repair: {{safe_state: [no-such-stop-motors-xyz]}}}}
        services:
          A: {{run: [motiond], env: {{PATH: "{tool.parent}"}}}}
          B: {{run: [bin/motiond], cwd: "{tmp_path}"}}
          C: {{run: [bin/motiond]}}
          D: {{run: [{tmp_path}/motiond-missing, --now]}}
          E: {{run: [sh, -c, "true"]}}
        """), "m.yaml")
    assert model.warnings == (
        "m.yaml:1:34: warning: defaults.repair.safe_state[0]: expected an executable program, "
        "absolute or on PATH, got 'no-such-stop-motors-xyz'",
        "m.yaml:5:13: warning: services.C.run[0]: expected an executable program, absolute or on "
        "PATH, got 'bin/motiond'",
        f"m.yaml:6:13: warning: services.D.run[0]: expected an executable program, absolute or on "
        f"PATH, got '{tmp_path}/motiond-missing'",
    )
    assert model.components["A"].params["backend"] == "process"


def test_unit_means_systemd_on_brokers_as_on_services():
    model = parse_model(textwrap.dedent("""\
        brokers: {mqtt: {unit: mosquitto.service}, tap: {}}
        services: {A: {unit: a.service}}
        """))
    assert model.components["mqtt"].params["backend"] == "systemd"
    assert model.components["mqtt"].restartable
    assert model.components["tap"].params["backend"] == "observe"
    assert model.components["A"].params["backend"] == "systemd"
    assert problems("brokers: {mqtt: {backend: systemd}}\n") == [
        "m.yaml:1:17: brokers.mqtt.unit: expected a systemd unit name for backend systemd, got nothing"]


def test_one_frame_connection_per_can_id_and_bus():
    got = problems("""\
        buses: {a: {interface: virtual, channel: a}, b: {interface: virtual, channel: b}}
        services: {A: {run: [a]}, B: {run: [b]}}
        connections:
          f1: {type: frame, from: A, to: [B], bus: a, cob_id: 0x123}
          f2: {type: frame, from: B, to: [A], bus: a, cob_id: 0x123}
          f3: {type: frame, from: B, to: [A], bus: b, cob_id: 0x123}
          f4: {type: frame, from: B, to: [A], bus: a, cob_id: 0x123, extended: true}
        """)
    assert got == [
        "m.yaml:5:3: connections.f2.cob_id: expected a CAN id no other frame on bus a has, got 0x123, "
        "already f1 (line 4)"]


def test_canopen_ids_used_as_the_protocol_does():
    got = problems("""\
        buses: {can0: {interface: virtual, channel: c}, plain: {interface: virtual, channel: p}}
        nodes: {drive: {node_id: 2, bus: can0}, sonar: {node_id: 3, bus: can0}}
        can_nodes: {lidar: {bus: can0}, j1939: {bus: plain}}
        services: {CAN: {run: [a]}}
        connections:
          SYNC: {type: frame, from: CAN, to: [drive], bus: can0, cob_id: 0x080}
          SYNC2: {type: frame, from: drive, to: [sonar], cob_id: 0x080}
          nmt: {type: frame, from: CAN, to: [drive], bus: can0, cob_id: 0x000}
          nmt2: {type: frame, from: lidar, to: [drive], cob_id: 0x000}
          lsync: {type: frame, from: lidar, to: [drive], cob_id: 0x080}
          emcy5: {type: frame, from: CAN, to: [drive], bus: can0, cob_id: 0x085}
          hb5: {type: frame, from: lidar, to: [CAN], cob_id: 0x705}
          hb2: {type: frame, from: drive, to: [CAN], cob_id: heartbeat}
          link: {type: frame, from: drive, to: [sonar], cob_id: sonar.rpdo1}
          pdo5: {type: frame, from: CAN, to: [drive], bus: can0, cob_id: 0x185}
          free: {type: frame, from: j1939, to: [CAN], cob_id: 0x085}
        """)
    assert got == [
        "m.yaml:7:3: connections.SYNC2.cob_id: expected a CAN id no other frame on bus can0 has, "
        "got 0x080, already SYNC (line 6)",
        "m.yaml:9:3: connections.nmt2.cob_id: expected NMT commands (0x000) from a master, not a node, "
        "got 0x000 from lidar",
        "m.yaml:10:3: connections.lsync.cob_id: expected SYNC (0x080) from a master or a CANopen node, "
        "not a plain CAN node, got 0x080 from lidar",
        "m.yaml:11:3: connections.emcy5.cob_id: expected the EMCY of a node of the model (0x085 is the "
        "EMCY of node_id 5, and no node on bus can0 has that node_id), got one from CAN",
        "m.yaml:12:3: connections.hb5.cob_id: expected the HEARTBEAT of a node of the model (0x705 is "
        "the HEARTBEAT of node_id 5, and no node on bus can0 has that node_id), got one from lidar",
        "m.yaml:13:3: connections.hb2.cob_id: expected a CAN id no other frame on bus can0 has, "
        "got 0x702, already drive.heartbeat (line 2)",
        "m.yaml:14:3: connections.link.cob_id: expected a frame for sonar from a master, not from "
        "another node (0x203 is the RPDO1 of node_id 3), got one from drive",
    ]


def test_the_first_definition_in_the_file_stands_and_references_to_a_dropped_one_are_quiet():
    got = problems("""\
        nodes: {X: {node_id: 2, bus: can0}}
        buses: {can0: {interface: virtual, channel: c}}
        services:
          X: {run: [a]}
          Y: {run: [b]}
        connections:
          e: {type: event, from: Yy, to: [X]}
          f: {type: event, from: Y, to: [X], inputs: [e]}
          g: 5
        observers:
          o: {type: alive, service: X}
          p: {type: periodic_event, event: e, max_gap_ms: 10}
          q: {type: conditional_event, event: f, after: g, within_ms: 10}
          r: {type: periodic_event, event: nope, max_gap_ms: 10}
          s: {type: heartbeat, node: X, consumer_ms: 500}
        """)
    assert got == [
        "m.yaml:1:9: nodes.X.heartbeat_ms: expected a heartbeat period in ms > 0 (observer s consumes "
        "it), got 0",
        "m.yaml:4:3: services.X: expected a component id used once, got 'X', already defined at line 1",
        "m.yaml:7:26: connections.e.from: expected one of the known components (X, Y, can0), got 'Yy'",
        "m.yaml:9:6: connections.g: expected a mapping, got 5",
        "m.yaml:14:36: observers.r.event: expected one of the known event connections (f), got 'nope'",
    ]


def test_a_long_list_of_known_names_is_cut():
    got = problems("services:\n" + "".join(f"  s{i:02}: {{run: [a]}}\n" for i in range(25))
                   + "observers:\n  o: {type: alive, service: nope}\n")
    assert got == ["m.yaml:28:29: observers.o.service: expected one of the known services or brokers "
                   "(s00, s01, s02, s03, s04, s05, s06, s07, s08, s09, s10, s11, s12, s13, s14, s15, "
                   "s16, s17, s18, s19, ... (5 more)), got 'nope'"]


def test_bus_channel_number_is_bounded():
    assert problems("buses: {can0: {interface: pcan, channel: 99999999999}}\n") == [
        "m.yaml:1:42: buses.can0.channel: expected a channel name or a number 0..1000000, got 99999999999"]
    assert parse_model("buses: {can0: {interface: pcan, channel: 1}}\n").components["can0"].params["channel"] == 1


def test_an_eds_path_too_long_for_the_os_is_a_problem_not_a_crash():
    got = problems(f"""\
        buses: {{can0: {{interface: virtual, channel: c}}}}
        nodes: {{drive: {{node_id: 2, bus: can0, eds: {"d" * 5000}.eds}}}}
        """)
    assert len(got) == 1 and got[0].startswith("m.yaml:2:45: nodes.drive.eds: expected an EDS file (relative to .), got ")


def test_a_bus_has_a_dead_and_a_degraded_mode_unless_its_model_says_otherwise():
    model = parse_model(textwrap.dedent("""\
        buses:
          can0: {interface: virtual, channel: a, prior: 0.04}
          can1: {interface: virtual, channel: b, fault_mode: all_outputs_fail}
          can2:
            interface: virtual
            channel: c
            modes:
              dead: {prior: 0.01, outputs: fail}
              degraded: {prior: 0.03, seen_by: [bus_state, emcy], restart: false}
        services: {A: {run: [a]}}
        """), "m.yaml")
    can0, can1, can2 = (model.components[b] for b in ("can0", "can1", "can2"))
    assert [(m.name, m.prior, m.outputs_fail, m.restart) for m in can0.fault_modes] == [
        ("dead", 0.04, True, True), ("degraded", 0.02, False, False)]
    assert can0.mode("degraded").seen_by == {ObserverType.BUS_STATE}
    assert [m.name for m in can1.fault_modes] == ["dead"]  # the old syntax: its one mode
    assert can2.prior == 0.03 and can2.best_mode.name == "degraded"
    assert can2.mode("degraded").seen_by == {ObserverType.BUS_STATE, ObserverType.EMCY}
    assert [(m.name, m.free) for m in model.components["A"].fault_modes] == [("abnormal", True)]
    with pytest.raises(KeyError, match="can1 has no mode 'degraded'; its modes: dead"):
        can1.mode("degraded")


def test_bad_modes_are_problems_at_their_lines():
    got = problems("""\
        buses:
          can0:
            interface: virtual
            channel: x
            prior: 0.1
            fault_mode: weak
            modes:
              dead: {outputs: die, seen_by: [nope], restart: 1}
              x: 3
          can1: {interface: virtual, channel: y, modes: {}}
        """)
    assert got == [
        "m.yaml:5:12: buses.can0.prior: expected prior per mode where modes are given, got 0.1",
        "m.yaml:6:17: buses.can0.fault_mode: expected fault_mode or modes, not both, got 'weak'",
        "m.yaml:8:13: buses.can0.modes.dead.prior: expected a probability in (0, 1), got nothing",
        "m.yaml:8:23: buses.can0.modes.dead.outputs: expected one of fail, free, got 'die'",
        "m.yaml:8:37: buses.can0.modes.dead.seen_by: expected observer types (periodic_event, "
        "conditional_event, periodic_call, threads, periodic_frame, conditional_frame, heartbeat, "
        "emcy, bus_state, alive, progress, memory, signal_range, signal_change, message_counter, "
        "node_guard), got 'nope'",
        "m.yaml:8:54: buses.can0.modes.dead.restart: expected true or false, got 1",
        "m.yaml:9:10: buses.can0.modes.x: expected a mapping, got 3",
        "m.yaml:10:49: buses.can1.modes: expected at least one mode, got an empty mapping",
    ]
