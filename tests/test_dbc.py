"""A bus's DBC files (cantools): messages become frames from their senders,
GenMsgCycleTime a periodic frame observer, and signal observers decode
their own signal. The DBC files are cantools' own test files
(tests/data/SOURCES); cantools itself encodes the frames the tests feed."""

from __future__ import annotations

import random
import shutil
import textwrap
from pathlib import Path
from types import SimpleNamespace

import cantools
import pytest

from candiag.errors import ModelError
from candiag.model import Kind, ObserverType, load_model
from candiag.model.dbc import read_dbc
from candiag.observers import build_observers
from candiag.observers.frames import FrameRouter
from candiag.observers.signals import decode_raw, physical

DATA = Path(__file__).parent / "data"
ABS = cantools.database.load_file(DATA / "abs.dbc")


def write_model(tmp_path: Path, text: str, *files: str) -> Path:
    for name in files:
        shutil.copy(DATA / name, tmp_path / name)
    path = tmp_path / "m.yaml"
    path.write_text(textwrap.dedent(text))
    return path


def model_problems(path: Path) -> list[str]:
    with pytest.raises(ModelError) as info:
        load_model(path)
    return [line.replace(f"{path}", "m.yaml", 1) for line in info.value.problems]


def abs_model(tmp_path: Path, observers: str = "") -> object:
    return load_model(write_model(tmp_path, """\
        buses: {can0: {interface: virtual, channel: c, dbc: abs.dbc}}
        can_nodes: {ABS: {bus: can0, prior: 0.1}}
        observers:
        """ + textwrap.indent(textwrap.dedent(observers), "  "), "abs.dbc"))


def frame(name: str, db=ABS, **signals) -> SimpleNamespace:
    msg = db.get_message_by_name(name)
    values = {s.name: 0 for s in msg.signals}
    values.update(signals)
    data = msg.encode(values, strict=False)
    return SimpleNamespace(arbitration_id=msg.frame_id, is_extended_id=msg.is_extended_frame,
                           is_error_frame=False, is_remote_frame=False, is_fd=False,
                           dlc=len(data), data=data)


def test_messages_become_frames_from_their_senders_as_can_nodes(tmp_path):
    model = abs_model(tmp_path)
    assert model.components["ABS"].prior == 0.1  # the model's own ABS stands
    drs = model.components["DRS_MM5_10"]
    assert (drs.kind, drs.params["bus"]) == (Kind.CAN_NODE, "can0")
    tx1 = model.connections["can0.MM5_10_TX1"]
    assert (tx1.producer, tx1.consumers, tx1.via, tx1.cob_id, tx1.extended) == \
        ("DRS_MM5_10", ("ABS",), "can0", 0x070, False)
    assert model.connections["can0.BREMSE_33"].producer == "ABS"
    assert "can0.ABS_Switch" not in model.connections
    assert [w.replace(str(tmp_path / "m.yaml"), "m.yaml") for w in model.warnings] == [
        "m.yaml:1:53: warning: buses.can0.dbc: expected messages with a sender in abs.dbc (those "
        "without one are not in the model), got 'ABS_Switch'"]
    assert len([c for c in model.connections if c.startswith("can0.")]) == 17


def test_gen_msg_cycle_time_gives_a_periodic_frame_observer(tmp_path):
    model = abs_model(tmp_path, """\
        mine: {type: periodic_frame, frame: can0.MM5_10_TX1, max_gap_ms: 15}
        """)
    cycle = model.observers["can0.BREMSE_33.cycle"]
    assert cycle.type is ObserverType.PERIODIC_FRAME and cycle.connection == "can0.BREMSE_33"
    assert (cycle.params["max_gap_ms"], cycle.params["dlc"]) == (30.0, 8)
    assert cycle.params["description"] == "GenMsgCycleTime 10 ms in abs.dbc"
    assert "can0.MM5_10_TX1.cycle" not in model.observers  # the model's own observer stands
    assert len([o for o in model.observers if o.endswith(".cycle")]) == 16


def test_an_extended_message_and_messages_without_senders(tmp_path):
    path = write_model(tmp_path, """\
        buses: {can0: {interface: virtual, channel: c, dbc: [attributes.dbc]}}
        """, "attributes.dbc")
    model = load_model(path)
    assert [m.extended for m in read_dbc(str(DATA / "attributes.dbc"))] == [True, False]
    assert [m.cycle_ms for m in read_dbc(str(DATA / "attributes.dbc"))] == [1000, None]
    assert not model.connections and not model.observers
    assert [w.replace(str(path), "m.yaml") for w in model.warnings] == [
        "m.yaml:1:54: warning: buses.can0.dbc: expected messages with a sender in attributes.dbc "
        "(those without one are not in the model), got 'TheMessage, TheOtherMessage'"]


def test_dbc_frames_pass_the_can_id_rules(tmp_path):
    # abs.dbc's MM5_10_TX2 is 0x080: SYNC where the bus has CANopen nodes
    path = write_model(tmp_path, """\
        buses: {can0: {interface: virtual, channel: c, dbc: abs.dbc}}
        nodes: {drive: {node_id: 2, bus: can0}}
        services: {CAN: {backend: observe}}
        connections:
          mine: {type: frame, from: CAN, to: [drive], bus: can0, cob_id: 0x070}
        """, "abs.dbc")
    assert model_problems(path) == [
        "m.yaml:1:53: connections.can0.MM5_10_TX2.cob_id: expected SYNC (0x080) from a master or a "
        "CANopen node, not a plain CAN node, got 0x080 from DRS_MM5_10",
        "m.yaml:5:3: connections.mine.cob_id: expected a CAN id no other frame on bus can0 has, "
        "got 0x070, already can0.MM5_10_TX1 (line 1)"]


def test_a_sender_the_model_has_on_another_bus_is_refused(tmp_path):
    path = write_model(tmp_path, """\
        buses:
          can0: {interface: virtual, channel: c, dbc: abs.dbc}
          can1: {interface: virtual, channel: d}
        can_nodes: {DRS_MM5_10: {bus: can1}}
        """, "abs.dbc")
    assert model_problems(path) == [
        f"m.yaml:2:47: buses.can0.dbc: expected senders on bus can0, got DRS_MM5_10 of {name} in "
        "abs.dbc, on bus can1" for name in ("MM5_10_TX1", "MM5_10_TX2", "MM5_10_TX3")]


def test_a_broken_or_missing_dbc_is_an_error_at_the_model_line(tmp_path):
    text = (DATA / "abs.dbc").read_bytes().replace(b"BO_ 835 BREMSE_33", b"BO_ x BREMSE_33")
    (tmp_path / "bad.dbc").write_bytes(text)
    path = write_model(tmp_path, """\
        buses:
          can0:
            interface: virtual
            channel: c
            dbc: [bad.dbc, missing.dbc]
        """)
    assert model_problems(path) == [
        "m.yaml:5:11: buses.can0.dbc: expected a DBC file that cantools reads, got bad.dbc: "
        "Invalid syntax at line 41, column 5: \"BO_ >>!<<x BREMSE_33: 8 ABS\"",
        "m.yaml:5:20: buses.can0.dbc: expected a DBC file that cantools reads, got missing.dbc: "
        "No such file or directory"]


def test_signal_observers_are_checked_against_the_dbc(tmp_path):
    path = write_model(tmp_path, """\
        buses: {can0: {interface: virtual, channel: c, dbc: abs.dbc}}
        observers:
          a: {type: signal_range, frame: can0.BREMSE_33, signal: nope}
          b: {type: message_counter, frame: can0.BREMSE_33}
          c: {type: signal_range, frame: can0.BREMSE_31, signal: Idle_Time}
          d: {type: signal_range, frame: can0.BREMSE_33, signal: whlspeed_FL, min: 10, max: 5}
          e: {type: signal_change, frame: can0.BREMSE_33, signal: whlspeed_FL}
        """, "abs.dbc")
    assert model_problems(path) == [
        "m.yaml:3:58: observers.a.signal: expected a signal of BREMSE_33 (whlspeed_FL, whlspeed_FR, "
        "whlspeed_RL, whlspeed_RR), got 'nope'",
        "m.yaml:4:6: observers.b.signal: expected a signal (BREMSE_33 has no multiplexer to count "
        "with), got nothing",
        "m.yaml:5:6: observers.c.min: expected a number (Idle_Time has no minimum in the DBC), got nothing",
        "m.yaml:6:85: observers.d.max: expected a number >= min (10), got 5",
        "m.yaml:7:6: observers.e.within_ms: expected a time in ms > 0, got nothing"]


def test_decoding_matches_cantools_on_every_signal_of_abs_dbc():
    rng = random.Random(7)
    for msg in read_dbc(str(DATA / "abs.dbc")):
        theirs = ABS.get_message_by_frame_id(msg.frame_id)
        pages = sorted({i for s in msg.signals for i in s.multiplexer_ids or ()})
        for _ in range(50):
            data = bytes(rng.randrange(256) for _ in range(msg.length))
            if pages:  # BREMSE_52: its multiplexer is byte 0, and cantools decodes only its pages
                assert msg.multiplexer.layout()["start"] == 0 and msg.multiplexer.length == 8
                data = bytes([rng.choice(pages)]) + data[1:]
            decoded = theirs.decode(data, decode_choices=False, scaling=False, allow_truncated=True)
            for sig in msg.signals:
                if sig.name in decoded:
                    assert decode_raw(data, sig.layout()) == decoded[sig.name], (msg.name, sig.name)


def test_decoding_big_endian_and_signed_signals_as_cantools_does(tmp_path):
    signals = [cantools.database.can.Signal(name, start, length, byte_order="big_endian",
                                            is_signed=signed)
               for name, start, length, signed in (("a", 7, 12, False), ("b", 11, 5, True),
                                                   ("c", 22, 17, True), ("d", 45, 1, False),
                                                   ("e", 63, 8, False))]
    db = cantools.database.can.Database([cantools.database.can.Message(0x123, "M", 8, signals)])
    (tmp_path / "be.dbc").write_text(db.as_dbc_string())
    [msg] = read_dbc(str(tmp_path / "be.dbc"))
    rng = random.Random(3)
    for _ in range(200):
        data = bytes(rng.randrange(256) for _ in range(8))
        decoded = db.decode_message(0x123, data, scaling=False)
        assert {s.name: decode_raw(data, s.layout()) for s in msg.signals} == decoded
    assert decode_raw(b"\x01", msg.signal("c").layout()) is None  # too short to hold it


def _fed(model, frames: list[tuple[float, SimpleNamespace]], until: float):
    logics = build_observers(model)
    for logic in logics.values():
        logic.reset(0.0)
    router = FrameRouter(model, "can0", logics)
    changes = []
    for now, msg in frames:
        router.route(now, msg)
        for oid in ("range", "stuck", "count", "mux"):
            if oid in logics and (t := logics[oid].tick(now)) is not None:
                changes.append((oid, t.state.value, round(t.at, 3)))
    for oid in ("range", "stuck", "count", "mux"):
        if oid in logics and (t := logics[oid].tick(until)) is not None:
            changes.append((oid, t.state.value, round(t.at, 3)))
    return logics, router, changes


def test_a_value_outside_the_dbc_range_is_violated_until_reset(tmp_path):
    model = abs_model(tmp_path, """\
        range: {type: signal_range, frame: can0.BREMSE_33, signal: whlspeed_FL}
        """)
    assert (model.observers["range"].params["min"], model.observers["range"].params["max"]) == (0, 100)
    # 0.015625 km/h a bit: 16 bits reach past the DBC's maximum of 100
    frames = [(0.01, frame("BREMSE_33", whlspeed_FL=50)), (0.02, frame("BREMSE_33", whlspeed_FL=99.9)),
              (0.03, frame("BREMSE_33", whlspeed_FL=120)), (0.04, frame("BREMSE_33", whlspeed_FL=10))]
    logics, router, changes = _fed(model, frames, 0.05)
    assert changes == [("range", "ok", 0.01), ("range", "violated", 0.03)]
    assert logics["range"].status(0.05)["detail"] == "whlspeed_FL = 120, outside [0, 100]"
    logics["range"].reset(0.06)
    assert logics["range"].tick(0.07) is None and logics["range"].state.value == "unknown"


def test_a_stuck_signal_is_violated_after_its_window(tmp_path):
    model = abs_model(tmp_path, """\
        stuck: {type: signal_change, frame: can0.MM5_10_TX1, signal: Yaw_Rate, within_ms: 100}
        """)
    moving = [(0.01 * i, frame("MM5_10_TX1", Yaw_Rate=i * 0.5)) for i in range(1, 20)]
    stuck = [(0.2 + 0.01 * i, frame("MM5_10_TX1", Yaw_Rate=3.0)) for i in range(30)]
    again = [(0.6, frame("MM5_10_TX1", Yaw_Rate=4.0))]
    logics, _, changes = _fed(model, moving + stuck + again, 0.65)
    assert changes == [("stuck", "ok", 0.01), ("stuck", "violated", 0.3), ("stuck", "ok", 0.6)]


def test_a_message_counter_must_step_by_one(tmp_path):
    model = abs_model(tmp_path, """\
        count: {type: message_counter, frame: can0.BREMSE_53, signal: Bremse_53_cnt}
        """)
    assert model.observers["count"].params["modulo"] == 4
    counts = [0, 1, 2, 3, 0, 1, 3, 0]  # wraps after 3; 2 was lost
    frames = [(0.01 * (i + 1), frame("BREMSE_53", Bremse_53_cnt=c)) for i, c in enumerate(counts)]
    logics, router, changes = _fed(model, frames, 0.1)
    assert changes == [("count", "ok", 0.02), ("count", "violated", 0.07)]
    assert logics["count"].detail == "Bremse_53_cnt went to 3, expected 2"


def test_the_dbc_multiplexer_as_the_counter(tmp_path):
    model = abs_model(tmp_path, """\
        mux: {type: message_counter, frame: can0.BREMSE_52}
        """)
    assert model.observers["mux"].params["sequence"] == [1, 2, 3, 4, 5, 6, 7]
    pages = [1, 2, 3, 4, 5, 6, 7, 1, 2, 2]
    frames = [(0.01 * (i + 1), frame("BREMSE_52", Mplx_SW_Info=p)) for i, p in enumerate(pages)]
    _, _, changes = _fed(model, frames, 0.2)
    assert changes == [("mux", "ok", 0.02), ("mux", "violated", 0.1)]


def test_a_multiplexed_signal_is_read_only_from_its_pages(tmp_path):
    model = abs_model(tmp_path, """\
        range: {type: signal_range, frame: can0.BREMSE_52, signal: SW_version_High_upper, max: 9}
        """)
    assert model.observers["range"].params["multiplexer"]["ids"] == [1]
    # page 2 carries BB_dig1 in the same byte: 200 there is no version
    frames = [(0.01, frame("BREMSE_52", Mplx_SW_Info=1, SW_version_High_upper=3)),
              (0.02, frame("BREMSE_52", Mplx_SW_Info=2, BB_dig1=200))]
    logics, _, changes = _fed(model, frames, 0.03)
    assert changes == [("range", "ok", 0.01)] and logics["range"].values == 1


def test_only_the_watched_messages_reach_a_signal_observer(tmp_path):
    model = abs_model(tmp_path, """\
        range: {type: signal_range, frame: can0.BREMSE_33, signal: whlspeed_FL}
        """)
    short = frame("BREMSE_33")
    short.data, short.dlc = short.data[:1], 1
    frames = [(0.01, frame("BREMSE_10")), (0.02, frame("ABS_Switch")), (0.03, short)]
    logics, router, changes = _fed(model, frames, 0.04)
    assert changes == [] and logics["range"].values == 0
    assert logics["range"].malformed == 1  # a frame too short for whlspeed_FL
    assert router.stats.unwatched == 1  # ABS_Switch: not in the model; BREMSE_10 has its cycle observer


def test_signal_observers_show_in_model_show_json(tmp_path, capsys):
    import json

    from candiag.cli import main

    abs_model(tmp_path, """\
        count: {type: message_counter, frame: can0.BREMSE_53, signal: Bremse_53_cnt}
        """)
    assert main(["model", "show", str(tmp_path / "m.yaml"), "--json"]) == 0
    shown = {o["id"]: o for o in json.loads(capsys.readouterr().out)["observers"]}
    assert shown["count"]["params"]["layout"] == {"start": 26, "length": 2, "little_endian": True,
                                                  "signed": False, "scale": 1.0, "offset": 0.0}
    assert physical(3, shown["count"]["params"]["layout"]) == 3.0
