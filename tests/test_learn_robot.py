"""``candiag model learn`` on the emulated robot's bus (integration tier).

One run of the emulated drive and sonar (candiag.emulate, the EDS files of
models/robot.yaml) with a SYNC producer every 20 ms, as the robot's CAN
service sends it, all on python-can ``virtual`` in this process. For 10 s
``model learn`` listens live while a second bus records the same frames;
the recording is then learned from as a log too. Both models must pass
``model check``, replay the recording without a word, hold every bus-level
observer of models/robot.yaml, and still catch each demo fault on the bus
(a recording of the fault made from the healthy one).
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from candiag.cli import main
from candiag.emulate import NodeSpec, run_nodes
from candiag.model import load_model
from candiag.replay import BUS_LEVEL

from .conftest import MODELS
from .test_frame_source import wait_until
from .test_replay import write_log

LEARN_S = 10.0
DRIVE_EDS, SONAR_EDS = MODELS / "eds" / "drive.eds", MODELS / "eds" / "sonar.eds"


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    """(live model, recording, recording's frames) of one 10 s run."""
    tmp = tmp_path_factory.mktemp("learn")
    channel = f"learn-{uuid.uuid4().hex[:8]}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    master = can.Bus(interface="virtual", channel=channel)
    recorder = can.Bus(interface="virtual", channel=channel)
    net = run_nodes([NodeSpec("drive", 2, DRIVE_EDS, 100, "drive"),
                     NodeSpec("sonar", 3, SONAR_EDS, 100, "sonar")], node_bus)
    frames: list[can.Message] = []
    stop = threading.Event()
    sync = None
    try:
        master.send(can.Message(arbitration_id=0x000, data=b"\x01\x00", is_extended_id=False))
        assert wait_until(lambda: all(n.state.value == "operational" for n in net))
        sync = master.send_periodic(can.Message(arbitration_id=0x080, dlc=0, is_extended_id=False),
                                    0.02)
        time.sleep(0.3)  # the first SYNCs and heartbeats since the start
        while recorder.recv(timeout=0) is not None:
            pass

        def record():
            while not stop.is_set():
                msg = recorder.recv(timeout=0.05)
                if msg is not None:
                    frames.append(msg)

        thread = threading.Thread(target=record)
        thread.start()
        live = tmp / "live.yaml"
        try:
            assert main(["model", "learn", "--interface", "virtual", "--channel", channel,
                         "--duration", str(LEARN_S), "-o", str(live)]) == 0
        finally:
            stop.set()
            thread.join()
    finally:
        if sync is not None:
            sync.stop()
        net.stop()
        for bus in (node_bus, master, recorder):
            bus.shutdown()
    log = tmp / "robot.log"
    write_log(log, frames)
    return live, log, frames


def _replay(capsys, model, log):
    capsys.readouterr()
    code = main(["replay", str(model), str(log), "--json"])
    *events, summary = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert summary["event"] == "summary"  # replay --json's last line
    return code, events


def _quiet(events):
    return [e for e in events if e["event"] not in ("ok",)]


def test_live_and_recorded_models_check_and_replay_the_recording_quietly(learned, tmp_path, capsys):
    live, log, frames = learned
    assert len(frames) > 0.9 * LEARN_S * (50 + 100 + 20)  # SYNC, two TPDOs, two heartbeats
    from_log = tmp_path / "from_log.yaml"
    assert main(["model", "learn", str(log), "-o", str(from_log)]) == 0
    err = capsys.readouterr().err
    assert "fill in: services.master" in err and "FILL IN" in from_log.read_text()
    for model in (live, from_log):
        assert main(["model", "check", str(model)]) == 0
        code, events = _replay(capsys, model, log)
        assert code == 0 and _quiet(events) == [], (model, _quiet(events))


def _bus_observers(model):
    """Each bus-level observer as (type, what it watches by CAN id or node id)."""
    out = {}
    for oid, obs in model.observers.items():
        if obs.type not in BUS_LEVEL or obs.params.get("implicit"):  # (the loader's, not learned)
            continue
        if obs.connection is not None:
            conn = model.connections[obs.connection]
            key = conn.cob_id
            if obs.params.get("after"):
                key = (key, model.connections[obs.params["after"]].cob_id)
        elif obs.type.value == "bus_state":
            key = "bus"
        else:
            key = model.components[obs.component].params["node_id"]
        out[(obs.type.value, key)] = obs
    return out


def test_every_bus_level_observer_of_the_robot_is_learned(learned):
    live, _, _ = learned
    hand = _bus_observers(load_model(MODELS / "robot.yaml"))
    got = _bus_observers(load_model(live))
    assert set(hand) <= set(got), set(hand) - set(got)
    for key, obs in hand.items():  # the same kind of check where the hand-written one has it
        if "dlc" in obs.params and obs.params["dlc"] is not None:
            assert got[key].params["dlc"] == obs.params["dlc"], key
    sync = got[("periodic_frame", 0x080)].params
    # SYNC every 20 ms from a thread on a shared 2-core machine: its longest
    # gap is the machine's, so only its order is pinned; the faults below
    # show that the bounds still catch a SYNC that stops
    assert 20 < sync["max_gap_ms"] <= 1000
    assert sync.get("min_gap_ms") is None or 0 < sync["min_gap_ms"] < 20
    hb = load_model(live).components["node2"].params
    assert hb["heartbeat_ms"] == 100


def _fault(frames, at_s, *, drop=(), after_drop=None, rewrite=None, insert=None):
    """The healthy frames with a fault from ``at_s`` on: ids dropped,
    heartbeats rewritten, a frame inserted."""
    t0 = frames[0].timestamp
    out = []
    inserted = False
    for msg in frames:
        late = msg.timestamp - t0 >= at_s
        if late and insert is not None and not inserted:
            out.append(can.Message(timestamp=msg.timestamp, arbitration_id=insert[0],
                                   data=insert[1], is_extended_id=False))
            inserted = True
        if late and msg.arbitration_id in drop:
            continue
        if late and rewrite is not None and msg.arbitration_id == rewrite[0]:
            msg = can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
                              data=rewrite[1], is_extended_id=False)
        out.append(msg)
    return out


@pytest.mark.parametrize("fault, blamed", [
    ("silent drive", ["node2"]),
    ("sonar pre-operational", ["node3"]),
    ("EMCY on the drive", ["node2"]),
    ("SYNC stops", ["master"]),
])
def test_the_learned_bounds_catch_each_demo_fault_on_the_bus(learned, tmp_path, capsys, fault, blamed):
    live, _, frames = learned
    at = LEARN_S / 2
    changed = {
        "silent drive": lambda: _fault(frames, at, drop={0x182, 0x702, 0x082}),
        "sonar pre-operational": lambda: _fault(frames, at, drop={0x183}, rewrite=(0x703, b"\x7f")),
        "EMCY on the drive": lambda: _fault(frames, at, insert=(0x082, bytes([0x10, 0x32, 1, 0, 0, 0, 0, 0]))),
        "SYNC stops": lambda: _fault(frames, at, drop={0x080, 0x182, 0x183}),
    }[fault]()
    log = tmp_path / "fault.log"
    write_log(log, changed)
    code, events = _replay(capsys, live, log)
    diagnoses = [e for e in events if e["event"] == "diagnosis"]
    assert code == 1 and diagnoses, events
    assert diagnoses[-1]["components"] == blamed
    first = min(e["t"] for e in events if e["event"] == "violated")
    assert at - 0.05 <= first <= at + 1.0  # nothing before the fault, caught within a second


def test_node_names_and_pdos_from_the_eds_files(learned, tmp_path, capsys):
    _, log, _ = learned
    out = tmp_path / "named.yaml"
    assert main(["model", "learn", str(log), "--eds", f"2={DRIVE_EDS}", "--eds", f"3={SONAR_EDS}",
                 "-o", str(out)]) == 0
    model = load_model(out)
    drive = model.components["candiag_emulated_drive"]
    assert drive.params["node_id"] == 2
    assert Path(drive.params["eds"]).resolve() == DRIVE_EDS.resolve()
    assert "candiag_emulated_drive.tpdo1" in model.connections
    assert "eds: \"" in out.read_text() and str(tmp_path) not in out.read_text()  # relative
    code, events = _replay(capsys, out, log)
    assert code == 0 and _quiet(events) == []
