"""``candiag model learn``: the statistics, the rules, the draft model and
the command line, on frames made here, on a real recording from a
python-can user (tests/data/issue_1256.asc), on real processes and a real
broker. The emulated robot's bus: tests/test_learn_robot.py."""

from __future__ import annotations

import json
import random
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from candiag.cli import main
from candiag.errors import AdapterError
from candiag.learn import BusLearner, Names, draft
from candiag.learn import rules
from candiag.learn.broker import BrokerLearner
from candiag.learn.sources import dbc_names, listen
from candiag.learn.stats import GapStats
from candiag.model import load_model

from .mqtt_fixtures import mosquitto  # noqa: F401
from .test_replay import robot_bus, write_log

DATA = Path(__file__).resolve().parent / "data"
ISSUE_1256 = DATA / "issue_1256.asc"


def frame(t, cob, data=b"", extended=False):
    return can.Message(timestamp=t, arbitration_id=cob, data=data, is_extended_id=extended)


def learned_model(tmp_path, frames, **kwargs):
    learner = BusLearner()
    for msg in frames:
        learner.feed(msg)
    path = tmp_path / "learned.yaml"
    path.write_text(draft(learner, **kwargs).text)
    return path, load_model(path)


# -- statistics ----------------------------------------------------------------
def test_quantiles_are_within_one_percent_and_memory_does_not_grow():
    rng = random.Random(7)
    gaps = [rng.lognormvariate(-4, 0.6) for _ in range(50_000)]
    stats = GapStats()
    for g in gaps:
        stats.add(g)
    exact = sorted(gaps)
    for q in (0.01, 0.5, 0.99, 0.999):
        true = exact[max(0, int(q * len(exact) + 0.999999) - 1)]
        assert true <= stats.quantile(q) <= true * 1.0101, q
    assert stats.quantile(1.0) == max(gaps) and stats.min == min(gaps)
    buckets = len(stats._buckets)
    for g in gaps:  # twice the gaps, the same spread: no new buckets
        stats.add(g)
    assert len(stats._buckets) == buckets < 1000
    assert GapStats().quantile(0.5) == 0.0


# -- the rules -------------------------------------------------------------------
def _stats(gaps):
    s = GapStats()
    for g in gaps:
        s.add(g)
    return s


def test_periodic_event_driven_and_rare_traffic():
    rng = random.Random(3)
    jitter = []  # every 10 ms, a late frame now and then with the next one right after it
    for i in range(500):
        jitter += [0.02, 0.00003] if i % 25 == 0 else [0.01]
    assert rules.traffic(_stats(jitter)) is rules.Traffic.PERIODIC
    assert rules.min_gap_ms(_stats(jitter)) is None  # not strictly periodic: no babbling bound
    events = [rng.expovariate(1 / 0.05) for _ in range(500)]
    assert rules.traffic(_stats(events)) is rules.Traffic.EVENT
    bursts = [0.001] * 4 * 100 + [0.5] * 100  # five frames at a time
    assert rules.traffic(_stats(bursts)) is rules.Traffic.EVENT
    assert rules.traffic(_stats([0.1] * (rules.MIN_GAPS - 1))) is rules.Traffic.RARE
    steady = _stats([0.02 + rng.uniform(-0.001, 0.001) for _ in range(500)])
    assert rules.traffic(steady) is rules.Traffic.PERIODIC
    assert rules.min_gap_ms(steady) == 9  # half the shortest (19.0..) gap
    assert rules.max_gap_ms(steady) == 63  # 3 x p99.9 (20.9..): above 1.5 x max
    one_outlier = _stats([0.02] * 5000 + [0.2])
    assert rules.max_gap_ms(one_outlier) == 300  # 1.5 x the longest: the recording passes


def test_heartbeat_period_is_its_round_setting():
    assert rules.heartbeat_ms(_stats([0.101] * 50)) == 100
    assert rules.heartbeat_ms(_stats([0.0253] * 50)) == 25
    assert rules.heartbeat_ms(_stats([0.115] * 50)) == 115


# -- the bus --------------------------------------------------------------------
def test_the_robot_bus_becomes_the_robots_bus_observers(tmp_path, capsys):
    path, model = learned_model(tmp_path, robot_bus(seconds=5))
    obs = model.observers
    assert {o: obs[o].type.value for o in obs if not obs[o].params.get("implicit")} == {
        "sync": "periodic_frame", "node2_tpdo1": "periodic_frame",
        "node2_tpdo1_after_sync": "conditional_frame", "node3_tpdo1": "periodic_frame",
        "node3_tpdo1_after_sync": "conditional_frame", "node2_heartbeat": "heartbeat",
        "node2_emcy": "emcy", "node3_heartbeat": "heartbeat", "node3_emcy": "emcy",
        "can0_state": "bus_state"}
    assert obs["sync"].params["max_gap_ms"] == 60 and obs["sync"].params["dlc"] == 0
    assert obs["node2_heartbeat"].params["states"] == ("operational",)
    assert model.connections["node2.tpdo1"].inputs == ("SYNC",)
    assert model.connections["SYNC"].consumers == ("node2", "node3")
    assert model.components["node2"].params["heartbeat_ms"] == 100
    text = path.read_text()
    # every bound carries its statistics, on the line above it
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if "max_gap_ms" in line or "within_ms" in line:
            assert lines[i - 1].lstrip().startswith("#") and "count=" in lines[i - 1], line
    assert "FILL IN: master is the CANopen master" in text
    log = tmp_path / "silent.log"
    write_log(log, robot_bus(seconds=5, sonar_until=2.5))
    assert main(["replay", str(path), str(log)]) == 1
    assert "AB(node3)" in capsys.readouterr().out


def test_a_frame_of_its_own_period_does_not_follow_sync(tmp_path):
    frames = robot_bus(seconds=4)
    frames += [frame(1000.0 + 0.0107 + i * 0.02, 0x281, bytes(2)) for i in range(200)]  # mid-cycle
    frames += [frame(1000.0 + 0.001 + i * 0.1, 0x282, bytes(2)) for i in range(40)]  # every 5th SYNC
    frames.sort(key=lambda m: m.timestamp)
    _, model = learned_model(tmp_path, frames)
    assert "node2_tpdo1_after_sync" in model.observers
    assert "frame_0x281_after_sync" not in model.observers
    assert "node2_tpdo2_after_sync" not in model.observers
    assert model.observers["node2_tpdo2"].params["max_gap_ms"] == 300  # 3 x p99.9
    assert model.connections["frame_0x281"].producer == "unknown"  # node 1 is not on the bus


def test_a_status_that_answers_each_command_follows_it(tmp_path, capsys):
    rng = random.Random(11)
    frames, t = [], 1000.0
    for i in range(400):
        frames.append(frame(1000.0 + i * 0.01, 0x100, bytes(8)))  # traffic between them
    while t < 1003.9:
        t += rng.uniform(0.02, 0.06)  # a command now and then
        frames.append(frame(t, 0x300, bytes(2)))
        frames.append(frame(t + rng.uniform(0.001, 0.003), 0x310, bytes(4)))  # its status
    frames.sort(key=lambda m: m.timestamp)
    path, model = learned_model(tmp_path, frames)
    obs = model.observers["frame_0x310_after_frame_0x300"]
    assert obs.params["after"] == "frame_0x300" and 3 <= obs.params["within_ms"] <= 10
    assert not any(o.endswith("_after_frame_0x310") or o.startswith("frame_0x100_after")
                   for o in model.observers)
    log = tmp_path / "bus.log"
    write_log(log, frames)
    assert main(["replay", str(path), str(log)]) == 0
    unanswered = [m for m in frames if not (m.arbitration_id == 0x310 and m.timestamp > 1002.0)]
    write_log(log, unanswered)
    capsys.readouterr()
    assert main(["replay", str(path), str(log)]) == 1
    assert "frame_0x310_after_frame_0x300: no frame within" in capsys.readouterr().out


def test_event_driven_ids_get_no_periodic_bound(tmp_path, capsys):
    rng = random.Random(5)
    frames, t = [], 1000.0
    for i in range(600):
        frames.append(frame(1000.0 + i * 0.01, 0x100, bytes(8)))
    while t < 1005.5:
        t += rng.expovariate(1 / 0.03)
        frames.append(frame(t, 0x300, bytes([rng.randrange(8)]) * rng.randrange(1, 8)))
    frames.append(frame(1003.0, 0x400, bytes(1)))  # once
    frames.sort(key=lambda m: m.timestamp)
    path, model = learned_model(tmp_path, frames)
    text = path.read_text()
    assert {o for o, spec in model.observers.items() if not spec.params.get("implicit")} == {"frame_0x100", "can0_state"}
    assert "frame_0x300 (0x300): event-driven, no periodic bound" in text
    assert "frame_0x400 (0x400): too rare to judge" in text
    log = tmp_path / "bus.log"
    write_log(log, frames)
    assert main(["replay", str(path), str(log)]) == 0


def test_two_recordings_are_learned_without_a_gap_between_them(tmp_path, capsys):
    first, second = tmp_path / "a.log", tmp_path / "b.log"
    write_log(first, robot_bus(t0=1000.0, seconds=3))
    write_log(second, robot_bus(t0=9000.0, seconds=3))
    out = tmp_path / "two.yaml"
    assert main(["model", "learn", str(first), str(second), "-o", str(out)]) == 0
    model = load_model(out)
    assert model.observers["sync"].params["max_gap_ms"] in (60, 61)  # 20 ms at t = 9000 s
    assert "node2_tpdo1_after_sync" in model.observers
    assert "1020 frames over 5.966 s" in out.read_text()  # 2 x 2.983 s, not the 8000 s between
    for log in (first, second):
        assert main(["replay", str(out), str(log)]) == 0


def test_extended_ids_error_frames_and_the_bus_state(tmp_path):
    frames = [frame(1000.0 + i * 0.05, 0x18FF0102, bytes(8), extended=True) for i in range(100)]
    errors = [can.Message(timestamp=1001.0 + i * 0.02, arbitration_id=0x004, is_error_frame=True,
                          data=bytes(8)) for i in range(30)]
    frames = sorted(frames + errors, key=lambda m: m.timestamp)
    path, model = learned_model(tmp_path, frames)
    conn = model.connections["frame_0x18FF0102"]
    assert conn.extended and conn.cob_id == 0x18FF0102
    assert model.observers["can0_state"].params["max_error_rate"] == 60  # 2 x 30 in one second
    log = tmp_path / "bus.log"
    write_log(log, frames)
    assert main(["replay", str(path), str(log)]) == 0


# -- a real recording -------------------------------------------------------------
def test_a_python_can_users_recording(tmp_path, capsys):
    out = tmp_path / "issue_1256.yaml"
    assert main(["model", "learn", str(ISSUE_1256), "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "fill in: can_nodes.unknown" in err and "fill in: buses.can0" in err
    assert main(["model", "check", str(out)]) == 0
    model = load_model(out)
    bounds = {model.connections[o.connection].cob_id: o.params for o in model.observers.values()
              if o.type.value == "periodic_frame"}
    assert set(bounds) == {0x10, 0x11, 0x12, 0x64, 0x65, 0x66}
    # 0x64: every 10 ms with real jitter (a late frame, then the next at once)
    assert bounds[0x64]["max_gap_ms"] == 61 and bounds[0x64].get("min_gap_ms") is None
    assert bounds[0x11]["max_gap_ms"] == 121 and bounds[0x11]["min_gap_ms"] == 9
    assert bounds[0x10]["max_gap_ms"] == 331 and bounds[0x10]["dlc"] == 8
    capsys.readouterr()
    assert main(["replay", str(out), str(ISSUE_1256), "--json"]) == 0
    *events, summary = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert events and {e["event"] for e in events} == {"ok"}
    assert summary["event"] == "summary"


# -- the command line ------------------------------------------------------------
def test_usage_errors_say_what_and_write_nothing(tmp_path, capsys):
    out = tmp_path / "out.yaml"
    cases = [
        ([], "nothing to learn from"),
        ([str(ISSUE_1256), "--interface", "virtual", "--channel", "x", "--duration", "1"],
         "not both"),
        (["--interface", "virtual"], "--interface needs --channel and --duration"),
        (["--service", "x=y"], "need --duration"),
        (["--eds", "200=x.eds", str(ISSUE_1256)], "expected NODE_ID=FILE (node id 1..127)"),
        (["--broker", "localhost", "--duration", "1"], "expected HOST:PORT"),
        (["--service", "nopattern", "--duration", "1"], "expected NAME=PATTERN"),
        (["--duration", "nan", str(ISSUE_1256)], "expected a finite number > 0"),
    ]
    for argv, message in cases:
        with pytest.raises(SystemExit) if "expected" in message else _no_raise():
            assert main(["model", "learn", *argv, "-o", str(out)]) == 2
        assert message in capsys.readouterr().err, argv
        assert not out.exists()


class _no_raise:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_an_existing_model_is_not_overwritten_and_a_broken_log_is_an_error(tmp_path, capsys):
    out = tmp_path / "robot.yaml"
    out.write_text("hand-written\n")
    assert main(["model", "learn", str(ISSUE_1256), "-o", str(out)]) == 2
    assert "exists (--force overwrites it)" in capsys.readouterr().err
    assert out.read_text() == "hand-written\n"
    assert main(["model", "learn", str(ISSUE_1256), "-o", str(out), "--force"]) == 0
    assert "frame_0x064" in out.read_text()
    garbage = tmp_path / "garbage.blf"  # a reader that stops: nothing after it is known
    garbage.write_bytes(b"LOGG" + bytes(range(256)) * 4)
    fresh = tmp_path / "fresh.yaml"
    assert main(["model", "learn", str(garbage), "-o", str(fresh)]) == 2
    assert "garbage.blf" in capsys.readouterr().err
    assert not fresh.exists()
    skipped = tmp_path / "skipped.log"  # a bad line: skipped and named, the rest learned
    skipped.write_text("(1.0) can0 123#00\n(1.1) can0 XYZ#zz\n(1.2) can0 123#00\n")
    assert main(["model", "learn", str(skipped), "-o", str(fresh)]) == 0
    assert "skipped.log: 1 unreadable line skipped (the first: line 2" in capsys.readouterr().err
    fresh.unlink()
    assert main(["model", "learn", str(tmp_path / "missing.log")]) == 2
    assert "missing.log" in capsys.readouterr().err
    empty = tmp_path / "empty.log"
    empty.write_text("")
    assert main(["model", "learn", str(empty), "-o", str(fresh)]) == 0
    assert "learned: no frame on bus can0: nothing learned from it" in capsys.readouterr().err
    assert "observers: {}" in fresh.read_text() and main(["model", "check", str(fresh)]) == 0


def test_stdout_gets_the_model_and_stderr_what_to_fill_in(capsys):
    assert main(["model", "learn", str(ISSUE_1256)]) == 0
    captured = capsys.readouterr()
    assert captured.out.startswith("# A draft model learned by `candiag model learn` from issue_1256.asc")
    assert "learned: the model: 4 places marked FILL IN to complete" in captured.err


def test_dbc_without_cantools_is_a_clear_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "cantools", None)  # import cantools fails, as where it is missing
    with pytest.raises(AdapterError, match=r"--dbc needs cantools \(pip install cantools\)"):
        dbc_names([str(DATA / "abs.dbc")], Names())
    assert main(["model", "learn", str(ISSUE_1256), "--dbc", str(DATA / "abs.dbc")]) == 2
    assert "error: --dbc needs cantools" in capsys.readouterr().err


def test_a_live_bus_is_listened_to_for_its_duration():
    class Clock:
        now = 0.0

        def __call__(self):
            self.now += 0.01
            return self.now

    bus = can.Bus(interface="virtual", channel="learn-listen", receive_own_messages=True)
    try:
        for i in range(5):
            bus.send(frame(0, 0x123, bytes([i])))
        learner, ticks = BusLearner(), []
        listen(bus, learner, 1.0, clock=Clock(), every=ticks.append)
        assert learner.ids[(0x123, False)].frames == 5
        assert 9 <= len(ticks) <= 11  # sampled every 0.1 s of its clock
    finally:
        bus.shutdown()


# -- processes and the broker ------------------------------------------------------
WORKER = "import time\nwhile True:\n    sum(range(20000))\n    time.sleep(0.02)\n"


def test_a_service_is_found_sampled_and_given_its_observers(tmp_path, capsys):
    marker = f"learn-worker-{time.monotonic_ns()}"
    child = subprocess.Popen([sys.executable, "-c", WORKER, marker])
    try:
        out = tmp_path / "svc.yaml"
        assert main(["model", "learn", "--service", f"worker={marker}", "--service",
                     "ghost=no-such-process-anywhere-xyz", "--duration", "3", "-o", str(out)]) == 0
        model = load_model(out)
        worker = model.components["worker"]
        assert worker.params["run"][:2] == (sys.executable, "-c")
        assert worker.params["backend"] == "process" and worker.params["match"] == marker
        assert model.observers["worker_alive"].type.value == "alive"
        within = model.observers["worker_progress"].params["within_ms"]
        assert 100 <= within <= 3000
        assert "ghost_alive" in model.observers and "ghost_progress" not in model.observers
        assert "fill in: services.ghost: not running while learning" in capsys.readouterr().err
    finally:
        child.kill()
        child.wait()


def test_broker_learner_pairs_calls_and_times_events():
    learner = BrokerLearner("127.0.0.1", 1883)
    for i in range(50):
        t = i * 0.1
        learner.message(t, "robot/event/Tick", b"{}")
        learner.message(t, "robot/call/x/request", json.dumps({"id": i}).encode())
        learner.message(t + 0.004, "robot/call/x/response", json.dumps({"id": i}).encode())
    learner.message(6.0, "robot/call/x/response", b"not json")
    learner.message(6.0, "robot/call/x/response", json.dumps({"id": 999}).encode())
    b = learner.broker
    assert set(b.events) == {"robot/event/Tick"} and set(b.calls) == {"robot/call/x"}
    call = b.calls["robot/call/x"]
    assert call.calls == 50 and call.answered == 50
    assert abs(call.answers.max - 0.004) < 1e-9
    assert b.events["robot/event/Tick"].gaps.count == 49


def test_a_real_broker_gives_events_and_calls(mosquitto, tmp_path, capsys):
    import socket
    import threading

    from candiag.sources import mqttwire

    stop = threading.Event()

    def publish():
        with socket.create_connection((mosquitto.host, mosquitto.port)) as sock:
            sock.sendall(mqttwire.connect("learn-publisher", 30))
            i = 0
            while not stop.is_set():
                sock.sendall(mqttwire.publish("learn/event/Tick", b"{}"))
                sock.sendall(mqttwire.publish("learn/call/x/request", json.dumps({"id": i}).encode()))
                sock.sendall(mqttwire.publish("learn/call/x/response", json.dumps({"id": i}).encode()))
                i += 1
                time.sleep(0.05)

    thread = threading.Thread(target=publish)
    thread.start()
    try:
        out = tmp_path / "broker.yaml"
        assert main(["model", "learn", "--broker", f"{mosquitto.host}:{mosquitto.port}",
                     "--topics", "learn/#", "--duration", "3", "-o", str(out)]) == 0
    finally:
        stop.set()
        thread.join()
    model = load_model(out)
    assert model.connections["learn.event.Tick"].topic == "learn/event/Tick"
    assert model.connections["learn.call.x"].type.value == "call"
    assert model.observers["learn_event_Tick"].type.value == "periodic_event"
    calls = model.observers["learn_call_x_calls"].params
    assert 50 < calls["max_gap_ms"] < 3000 and calls["answer_within_ms"] >= 1
    assert "fill in: services.client" in capsys.readouterr().err


def test_dbc_names_name_the_frames_and_their_senders(tmp_path, capsys):
    pytest.importorskip("cantools")
    frames = []
    for i in range(300):
        t = 1000.0 + i * 0.01
        frames.append(frame(t, 0x343, bytes(8)))  # BREMSE_33 from ABS
        if i % 2 == 0:
            frames.append(frame(t + 0.001, 0x080, bytes(8)))  # MM5_10_TX2 from DRS_MM5_10, not SYNC
        frames.append(frame(t + 0.002, 0x123, bytes(2)))  # in no DBC
    log = tmp_path / "abs.log"
    write_log(log, frames)
    out = tmp_path / "abs.yaml"
    assert main(["model", "learn", str(log), "--dbc", str(DATA / "abs.dbc"), "-o", str(out)]) == 0
    model = load_model(out)
    assert model.connections["BREMSE_33"].producer == "ABS"
    assert model.connections["MM5_10_TX2"].producer == "DRS_MM5_10"
    assert model.connections["frame_0x123"].producer == "unknown"
    assert {c for c, comp in model.components.items()
            if comp.kind.value == "can_node" and not comp.implicit} == {"ABS", "DRS_MM5_10", "unknown"}
    assert "master" not in model.components  # 0x080 is the DBC's message here, not SYNC
    assert main(["replay", str(out), str(log)]) == 0


def test_a_systemd_unit_that_is_not_running_is_still_written(tmp_path, capsys):
    out = tmp_path / "unit.yaml"
    assert main(["model", "learn", "--unit", "candiag-learn-none.service", "--duration", "0.3",
                 "-o", str(out)]) == 0
    svc = load_model(out).components["candiag-learn-none"]
    assert svc.params["backend"] == "systemd" and svc.params["unit"] == "candiag-learn-none.service"
    assert "fill in: services.candiag-learn-none: not running while learning" in capsys.readouterr().err


def test_a_broker_that_is_not_there_is_a_clear_error(capsys):
    import socket

    with socket.socket() as sock:  # a free port, closed again: nothing listens there
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    assert main(["model", "learn", "--broker", f"127.0.0.1:{port}", "--duration", "0.2"]) == 2
    assert f"error: cannot connect to broker 127.0.0.1:{port}" in capsys.readouterr().err


def test_names_yaml_would_misread_are_quoted_and_ids_stay_unique(tmp_path):
    learner = BrokerLearner("127.0.0.1", 1883)
    for i in range(30):
        for topic in ("on", "a/b", "a.b", "robot/event/X"):
            learner.message(i * 0.1, topic, b"{}")
    learner.broker.duration_s = 3.0
    path = tmp_path / "topics.yaml"
    path.write_text(draft(None, broker=learner.broker).text)
    model = load_model(path)
    topics = {c.id: c.topic for c in model.connections.values()}
    assert topics == {"on": "on", "a.b": "a/b", "a.b_2": "a.b", "robot.event.X": "robot/event/X"}
    assert model.observers["on"].params["max_gap_ms"] == 300


def test_a_service_named_master_is_the_master(tmp_path, capsys):
    log = tmp_path / "bus.log"
    write_log(log, robot_bus(seconds=2))
    out = tmp_path / "m.yaml"
    assert main(["model", "learn", str(log), "--service", "master=no-such-process-xyz",
                 "--duration", "0.2", "-o", str(out)]) == 0
    model = load_model(out)
    assert model.connections["SYNC"].producer == "master"
    assert model.components["master"].params["match"] == "no-such-process-xyz"
    assert "services.master: the service that sends SYNC" not in capsys.readouterr().err
    assert main(["model", "learn", "--service", "a=x", "--unit", "a.service", "--duration", "1"]) == 2
    assert "a service named twice (--service, --unit): a" in capsys.readouterr().err
