"""The files devices come with: a node's EDS or DCF (canopen's importer)
gives its PDOs' COB-IDs and timing where the model does not; a file that
does not load is a problem at the model line that names it. The files are
third-party ones (tests/data/SOURCES)."""

from __future__ import annotations

import shutil
import textwrap
from pathlib import Path

import pytest

from candiag.cli import main
from candiag.errors import ModelError
from candiag.model import ObserverType, load_model

DATA = Path(__file__).parent / "data"

BUS_AND_MASTER = """\
buses: {can0: {interface: virtual, channel: c}}
services: {CAN: {backend: observe}}
"""


def write_model(tmp_path: Path, body: str, *files: str) -> Path:
    for name in files:
        shutil.copy(DATA / name, tmp_path / name)
    path = tmp_path / "m.yaml"
    path.write_text(BUS_AND_MASTER + textwrap.dedent(body))
    return path


def model_problems(path: Path) -> list[str]:
    with pytest.raises(ModelError) as info:
        load_model(path)
    return [line.replace(f"{path}", "m.yaml", 1) for line in info.value.problems]


def test_pdo_cob_ids_come_from_the_eds_where_the_model_gives_none(tmp_path):
    # e35.eds (a third-party drive) holds configured ParameterValues, as a
    # DCF does: its TPDO1 is 0x1A0 and its RPDO1 0x220 whatever the node id,
    # not the predefined 0x185 and 0x205 of node 5
    path = write_model(tmp_path, """\
        nodes: {drive: {node_id: 5, bus: can0, eds: e35.eds}}
        connections:
          status: {type: frame, from: drive, to: [CAN], cob_id: tpdo1}
          command: {type: frame, from: CAN, to: [drive], bus: can0, cob_id: drive.rpdo1}
          emcy: {type: frame, from: drive, to: [CAN], cob_id: emcy}
        """, "e35.eds")
    model = load_model(path)
    assert model.connections["status"].cob_id == 0x1A0
    assert model.connections["command"].cob_id == 0x220
    assert model.connections["emcy"].cob_id == 0x085  # not a PDO: the predefined set's
    tpdo1 = model.components["drive"].params["pdos"]["tpdo1"]
    assert (tpdo1.transmission_type, tpdo1.inhibit_ms, tpdo1.event_ms, tpdo1.valid) == (1, 100.0, 0, True)


def test_nodeid_expressions_resolve_to_the_models_node_id(tmp_path):
    path = write_model(tmp_path, """\
        nodes: {io: {node_id: 9, bus: can0, eds: sample.eds}}
        connections:
          inputs: {type: frame, from: io, to: [CAN], cob_id: tpdo4}
        """, "sample.eds")
    model = load_model(path)
    assert model.connections["inputs"].cob_id == 1152 + 9  # "$NODEID+1152"
    assert model.components["io"].params["pdos"]["tpdo4"].transmission_type == 0


def test_the_models_sdo_writes_stand_over_the_eds_and_time_a_periodic_observer(tmp_path):
    path = write_model(tmp_path, """\
        nodes:
          drive:
            node_id: 5
            bus: can0
            eds: e35.eds
            sdo:
              - {index: 0x1800, subindex: 1, value: 0x40000190, size: 4}
              - {index: 0x1800, subindex: 2, value: 254, size: 1}
              - {index: 0x1800, subindex: 5, value: 20, size: 2}
              - {index: 0x1801, subindex: 1, value: 0x20012345, size: 4}
        connections:
          status: {type: frame, from: drive, to: [CAN], cob_id: tpdo1}
          wide: {type: frame, from: drive, to: [CAN], cob_id: tpdo2}
        observers:
          status_every: {type: periodic_frame, frame: status}
          status_own: {type: periodic_frame, frame: status, max_gap_ms: 45, min_gap_ms: 1}
        """, "e35.eds")
    model = load_model(path)
    assert model.connections["status"].cob_id == 0x190
    assert (model.connections["wide"].cob_id, model.connections["wide"].extended) == (0x12345, True)
    # event timer 20 ms (the model's) x 3; half the EDS's inhibit time of 100 ms
    assert model.observers["status_every"].params["max_gap_ms"] == 60.0
    assert model.observers["status_every"].params["min_gap_ms"] == 50.0
    assert model.observers["status_every"].type is ObserverType.PERIODIC_FRAME
    assert model.observers["status_own"].params["max_gap_ms"] == 45
    assert model.observers["status_own"].params["min_gap_ms"] == 1


def test_a_pdo_with_no_event_timer_needs_max_gap_ms(tmp_path):
    path = write_model(tmp_path, """\
        nodes: {drive: {node_id: 5, bus: can0, eds: e35.eds}}
        connections:
          status: {type: frame, from: drive, to: [CAN], cob_id: tpdo1}
          other: {type: frame, from: drive, to: [CAN], cob_id: 0x301}
        observers:
          status_every: {type: periodic_frame, frame: status}
          other_every: {type: periodic_frame, frame: other}
        """, "e35.eds")
    assert model_problems(path) == [
        "m.yaml:8:17: observers.status_every.max_gap_ms: expected a time in ms > 0, got nothing, "
        "and tpdo1 of drive has no event timer to derive it from (transmission type 1, event timer 0 ms)",
        "m.yaml:9:16: observers.other_every.max_gap_ms: expected a time in ms > 0, got nothing",
    ]


def test_a_pdo_the_eds_marks_not_valid_is_a_warning(tmp_path):
    path = write_model(tmp_path, """\
        nodes: {drive: {node_id: 5, bus: can0, eds: e35.eds}}
        connections:
          command: {type: frame, from: CAN, to: [drive], bus: can0, cob_id: drive.rpdo2}
        """, "e35.eds")
    model = load_model(path)
    assert model.connections["command"].cob_id == 0x320
    assert [w.replace(str(path), "m.yaml", 1) for w in model.warnings] == [
        "m.yaml:5:69: warning: connections.command.cob_id: expected a valid PDO (bit 31 of 0x1401 "
        "sub 1 is set in the EDS of drive, and no sdo write of the model clears it), got 'drive.rpdo2'"]


def test_a_dcf_parameter_value_stands_over_the_default(tmp_path):
    text = (DATA / "sample.eds").read_text()
    section = "[1800sub1]\nParameterName=COB-ID use by TPDO 1\n"
    assert section in text
    (tmp_path / "io.dcf").write_text(text.replace(section, section + "ParameterValue=0x1F0\n"))
    path = write_model(tmp_path, """\
        nodes: {io: {node_id: 16, bus: can0, eds: io.dcf}}
        connections:
          inputs: {type: frame, from: io, to: [CAN], cob_id: tpdo1}
          more: {type: frame, from: io, to: [CAN], cob_id: tpdo2}
        """)
    model = load_model(path)
    assert model.connections["inputs"].cob_id == 0x1F0
    assert model.connections["more"].cob_id == 640 + 16


def test_a_dcf_made_for_another_node_id_is_refused(tmp_path):
    text = (DATA / "sample.eds").read_text()
    assert "[DeviceComissioning]\nNodeID=0x10\n" in text  # canopen's sample is commissioned as node 16
    (tmp_path / "io.dcf").write_text(text)
    path = write_model(tmp_path, """\
        nodes:
          io: {node_id: 9, bus: can0, eds: io.dcf}
          io16: {node_id: 16, bus: can0, eds: io.dcf}
        """)
    assert model_problems(path) == [
        "m.yaml:4:36: nodes.io.eds: expected a DCF for node_id 9, got io.dcf, made for node_id 16 "
        "(its DeviceComissioning NodeID)"]


def test_a_real_eds_canopen_cannot_import_is_an_error_at_the_model_line(tmp_path):
    # CANopenNode's profile leaves VendorNumber empty: canopen 2.4 refuses it
    # (and so would the node's repair, which loads it with canopen too)
    path = write_model(tmp_path, """\
        nodes:
          dev: {node_id: 3, bus: can0, eds: DS301_profile.eds}
        """, "DS301_profile.eds")
    assert model_problems(path) == [
        "m.yaml:4:37: nodes.dev.eds: expected an EDS or DCF file that canopen imports, got "
        "DS301_profile.eds: ValueError: invalid literal for int() with base 0: ''"]


@pytest.mark.parametrize("damage, got", [
    (lambda text: text[:300], "bad.eds:18: a line that is no 'key = value' nor '[section]': 'Bau'"),
    (lambda text: text + "[1800sub1]\n", "bad.eds:1131: section '1800sub1' twice"),
    (lambda text: "Vendor=1\n" + text, "bad.eds:1: a '[section]' before the first key, got 'Vendor=1'"),
])
def test_a_broken_eds_is_named_with_its_own_line(tmp_path, damage, got):
    text = (DATA / "sample.eds").read_text()
    (tmp_path / "bad.eds").write_text(damage(text))
    path = write_model(tmp_path, """\
        nodes: {io: {node_id: 9, bus: can0, eds: bad.eds}}
        """)
    assert model_problems(path) == [
        f"m.yaml:3:42: nodes.io.eds: expected an EDS or DCF file that canopen imports, got {got}"]


def test_model_check_loads_every_eds_and_names_each_broken_one(tmp_path, capsys):
    (tmp_path / "empty.eds").write_text("")
    path = write_model(tmp_path, """\
        nodes:
          a: {node_id: 1, bus: can0, eds: e35.eds}
          b: {node_id: 2, bus: can0, eds: DS301_profile.eds}
          c: {node_id: 3, bus: can0, eds: missing.eds}
          d: {node_id: 4, bus: can0, eds: sample.eds}
        """, "e35.eds", "DS301_profile.eds", "sample.eds")
    code = main(["model", "check", str(path)])
    _, err = capsys.readouterr()
    lines = err.replace(str(path), "m.yaml").splitlines()
    assert code == 2
    assert lines == [
        "m.yaml:5:35: nodes.b.eds: expected an EDS or DCF file that canopen imports, got "
        "DS301_profile.eds: ValueError: invalid literal for int() with base 0: ''",
        f"m.yaml:6:35: nodes.c.eds: expected an EDS file (relative to {tmp_path}), got 'missing.eds'",
        "error: broken model (2 problems)"]
